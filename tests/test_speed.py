"""Speed options (pebl.speed): they stay close to the float32 reference, and are named in a
run's identity only when set."""

from __future__ import annotations

import copy
import os
import platform
from pathlib import Path

import pytest
import torch

from pebl import algos
from pebl.data import Batch
from pebl.errors import PeblError
from pebl.speed import SpeedOptions, last_gradients, relative_difference
from pebl.train import TrainConfig, run_identity_config


def _sac_batch(n: int = 64, heads: int = 4) -> Batch:
    g = torch.Generator().manual_seed(1)
    return Batch(
        obs=torch.randn(n, 4, generator=g),
        action=torch.rand(n, 2, generator=g) * 2 - 1,
        next_obs=torch.randn(n, 4, generator=g),
        reward=torch.rand(n, generator=g),
        terminal=(torch.rand(n, generator=g) > 0.9).float(),
        mask=torch.rand(n, heads, generator=g) < 0.8,
    )


def _pair(option: SpeedOptions):
    _, cfg_cls, _ = algos.lookup("pebl_sac")
    torch.manual_seed(0)
    ref = algos.build("pebl_sac", (4,), 2, cfg_cls(heads=4, hidden=(32, 32), actor_hidden=(32,)))
    fast = copy.deepcopy(ref)
    fast.set_speed(option)
    return ref, fast


def test_bf16_update_close_to_float32_and_weights_stay_float32():
    ref, fast = _pair(SpeedOptions(precision="bf16"))
    batch = _sac_batch()
    m_ref, m_fast = ref.update(batch), fast.update(batch)
    rel = relative_difference(last_gradients(fast), last_gradients(ref))
    assert 0 < rel < 0.05  # differs (bf16 is really used) but stays close
    assert abs(float(m_fast["critic_loss"]) / float(m_ref["critic_loss"]) - 1) < 0.05
    assert all(p.dtype == torch.float32 for m in fast.modules() for p in m.parameters())
    assert all(v.dtype == torch.float32 for v in m_fast.values() if v.is_floating_point())


def test_compiled_update_matches_eager():
    ref, fast = _pair(SpeedOptions(compile=True))
    batch = _sac_batch()
    for _ in range(2):
        m_ref, m_fast = ref.update(batch), fast.update(batch)
    assert relative_difference(last_gradients(fast), last_gradients(ref)) < 1e-4
    assert abs(float(m_fast["critic_loss"]) - float(m_ref["critic_loss"])) < 1e-4


def test_unknown_precision_is_a_clear_error():
    with pytest.raises(PeblError, match="unknown precision 'fp8'"):
        SpeedOptions(precision="fp8")


def test_speed_options_enter_a_run_identity_only_when_set():
    default = run_identity_config(TrainConfig())
    assert "compile" not in default and "precision" not in default and "progress" not in default
    fast = run_identity_config(TrainConfig(compile=True, precision="bf16"))
    assert fast["compile"] is True and fast["precision"] == "bf16"


def test_auto_precision_keeps_a_started_runs_precision_where_it_runs_at_speed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    """--precision auto on a run already started (the machine may have changed since): it
    keeps the precision its checkpoint's identity records where the device computes it
    natively, and a bf16 run on a device without native bf16 is refused in one line."""
    import json

    from pebl.experiments.grid import run_precision
    from pebl.rundir import started_precision

    def started(name: str, precision: str | None) -> Path:
        run = tmp_path / name
        run.mkdir()
        tc = {} if precision is None else {"precision": precision}
        identity = json.dumps({"train_config": tc})
        torch.save({"identity_json": identity, "step": 10}, run / "checkpoint.pt")
        return run

    fresh, f32, bf16 = tmp_path / "fresh", started("f32", None), started("bf16", "bf16")
    assert started_precision(fresh) is None and started_precision(f32) == "float32"
    assert started_precision(bf16) == "bf16"
    for native in (True, False):
        monkeypatch.setattr("pebl.speed.native_bf16", lambda device="cpu", n=native: n)
        resolved = "bf16" if native else "float32"
        assert run_precision("auto", resolved, fresh, "cpu") == resolved
        assert run_precision("auto", resolved, f32, "cpu") == "float32"
        assert run_precision("float32", "float32", bf16, "cpu") == "float32"  # asked: as asked
    monkeypatch.setattr("pebl.speed.native_bf16", lambda device="cpu": True)
    assert run_precision("auto", "bf16", bf16, "cpu") == "bf16"
    monkeypatch.setattr("pebl.speed.native_bf16", lambda device="cpu": False)
    with pytest.raises(PeblError, match="started in bf16 under --precision auto.*--precision bf16"):
        run_precision("auto", "float32", bf16, "cpu")


def test_a_copied_algorithm_does_not_share_the_original_wrappers():
    ref, fast = _pair(SpeedOptions(precision="bf16"))
    batch = _sac_batch()
    fast.update(batch)
    twin = copy.deepcopy(fast)
    assert twin._fast == {}
    twin.update(batch)  # steps the twin's own networks, not the original's
    a = [p.detach() for p in fast.critic.parameters()]
    b = [p.detach() for p in twin.critic.parameters()]
    assert any(not torch.equal(x, y) for x, y in zip(a, b, strict=True))


def _baseline_pair(name: str, option: SpeedOptions):
    _, cfg_cls, _ = algos.lookup(name)
    sizes = (
        {"hidden": (32, 32), "actor_hidden": (32, 32), "vae_hidden": (32, 32)}
        if name == "bcq_vae"
        else {"hidden": (32, 32), "actor_hidden": (32,)}
    )
    torch.manual_seed(0)
    ref = algos.build(name, (4,), 2, cfg_cls(**sizes))
    fast = copy.deepcopy(ref)
    fast.set_speed(option)
    return ref, fast


@pytest.mark.parametrize("name", ["bcq_vae", "cql", "sac"])
def test_baselines_run_bf16_close_to_float32(name):
    ref, fast = _baseline_pair(name, SpeedOptions(precision="bf16"))
    batch = _sac_batch()
    m_ref, m_fast = ref.update(batch), fast.update(batch)
    assert fast._fast  # the update went through the accelerated wrappers
    rel = relative_difference(last_gradients(fast), last_gradients(ref))
    assert 0 < rel < 0.05
    assert abs(float(m_fast["critic_loss"]) / float(m_ref["critic_loss"]) - 1) < 0.05
    assert all(p.dtype == torch.float32 for m in fast.modules() for p in m.parameters())


@pytest.mark.parametrize("name", ["bcq_vae", "cql"])
def test_compiled_baseline_update_matches_eager(name):
    ref, fast = _baseline_pair(name, SpeedOptions(compile=True))
    batch = _sac_batch()
    for _ in range(2):
        m_ref, m_fast = ref.update(batch), fast.update(batch)
    assert relative_difference(last_gradients(fast), last_gradients(ref)) < 1e-4
    assert abs(float(m_fast["critic_loss"]) - float(m_ref["critic_loss"])) < 1e-4


def _minatar_batch():
    """A fixed batch of 32 MinAtar-shaped transitions (4 channels, 6 actions)."""
    g = torch.Generator().manual_seed(1)
    return Batch(
        obs=torch.rand(32, 4, 10, 10, generator=g) > 0.8,
        action=torch.randint(6, (32,), generator=g),
        next_obs=torch.rand(32, 4, 10, 10, generator=g) > 0.8,
        reward=torch.rand(32, generator=g),
        terminal=(torch.rand(32, generator=g) > 0.9).float(),
        mask=None,
    )


@pytest.mark.parametrize("name", ["ddqn", "cql_discrete", "bcq"])
def test_compiled_discrete_baseline_update_matches_eager(name):
    """DDQN, discrete CQL and discrete BCQ run their forward maths through one compiled
    function (``forward_terms``): the same updates to reassociation."""
    _, cfg_cls, _ = algos.lookup(name)
    torch.manual_seed(0)
    ref = algos.build(name, (4, 10, 10), 6, cfg_cls(hidden=(16,), target_update_every=2))
    fast = copy.deepcopy(ref)
    fast.set_speed(SpeedOptions(compile=True))
    batch = _minatar_batch()
    for _ in range(3):  # across a target copy
        m_ref, m_fast = ref.update(batch), fast.update(batch)
    assert fast._fast  # the update went through the compiled wrapper
    assert relative_difference(last_gradients(fast), last_gradients(ref)) < 1e-4
    assert abs(float(m_fast["loss"]) - float(m_ref["loss"])) < 1e-4 * abs(float(m_ref["loss"]))


def test_fast_wrappers_are_cached_per_function_not_per_name():
    ref, fast = _pair(SpeedOptions(precision="bf16"))
    # two modules' forwards share a name but are different functions of different objects
    actor, critic = fast.fast(fast.actor.forward), fast.fast(fast.critic.forward)
    assert actor is not critic
    assert fast.fast(fast.critic.forward) is critic  # a fresh binding finds the cached wrapper
    assert len(fast._fast) == 2


def test_compiling_raises_dynamos_recompile_limit_and_allocator_tuning_is_idempotent(
    monkeypatch: pytest.MonkeyPatch,
):
    """Each algorithm object compiles its own entry of a shared function: past dynamo's
    default limit of 8 the next one would run eager without a word."""
    import ctypes
    import platform

    from pebl.speed import accelerate, keep_freed_memory

    accelerate(lambda x: x + 1, SpeedOptions(compile=True), torch.device("cpu"))
    assert torch._dynamo.config.recompile_limit >= 256
    tuned = keep_freed_memory()
    assert tuned is (platform.libc_ver()[0] == "glibc")  # glibc's mallopt takes both settings

    def no_libc(*args: object, **kwargs: object) -> None:
        raise OSError("libc is not loaded again once the allocator is tuned")

    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    assert keep_freed_memory() is tuned  # the second call answers from the first's result


def test_the_allocator_setting_has_a_way_out(monkeypatch: pytest.MonkeyPatch):
    """``PEBL_KEEP_FREED_MEMORY=0`` leaves glibc's defaults: libc is never called; a value
    other than 0 or 1 is a one-line error."""
    import ctypes

    import pebl.speed
    from pebl.speed import keep_freed_memory

    def no_libc(*args: object, **kwargs: object) -> None:
        raise AssertionError("libc must not be called with PEBL_KEEP_FREED_MEMORY=0")

    monkeypatch.setattr(pebl.speed, "_allocator_tuned", False)
    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    monkeypatch.setenv("PEBL_KEEP_FREED_MEMORY", "0")
    assert keep_freed_memory() is False
    monkeypatch.setenv("PEBL_KEEP_FREED_MEMORY", "maybe")
    with pytest.raises(PeblError, match="PEBL_KEEP_FREED_MEMORY='maybe'"):
        keep_freed_memory()


LARGE_BLOCKS = """
import resource, torch, torch.nn.functional as F
from pebl.speed import keep_freed_memory
assert keep_freed_memory()
torch.set_num_threads(1)
g = torch.Generator().manual_seed(0)
w1, w2 = torch.randn(30, 14, 256, generator=g), torch.randn(30, 256, 256, generator=g)
kept = []
with torch.no_grad():
    for _ in range(16):  # a prior table's chunks: two 125 MB activations each
        x = torch.randn(4096, 14, generator=g).expand(30, -1, -1)
        h = F.elu(torch.bmm(F.elu(torch.bmm(x, w1)), w2))
        kept.append(h[:, :, 0].clone())  # a small block kept between the large ones
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="a glibc allocator setting")
def test_kept_freed_memory_does_not_grow_on_a_loop_of_large_blocks():
    """Blocks above the mmap threshold are mapped and returned; with the threshold at 256 MB
    this loop peaked at 3.1 GB (6.0 GB over 40 chunks); at 32 MB at 0.62 GB (0.63 over 40)."""
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PEBL_KEEP_FREED_MEMORY": "1"}
    out = subprocess.run(
        [sys.executable, "-c", LARGE_BLOCKS], capture_output=True, text=True, env=env, check=True
    )
    peak_gb = float(out.stdout.split()[-1])
    assert peak_gb < 1.2, f"peak resident {peak_gb:.2f} GB over 16 chunks of 2 x 125 MB"


PRIOR_TABLE = """
import ctypes, torch
from pebl.speed import keep_freed_memory
assert keep_freed_memory()
from pebl.nets.policies import CriticEnsemble
class MallInfo2(ctypes.Structure):
    names = "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost"
    _fields_ = [(name, ctypes.c_size_t) for name in names.split()]
libc = ctypes.CDLL("libc.so.6")
libc.mallinfo2.restype = MallInfo2
def held():  # bytes glibc holds from the system: its heap plus its mmapped blocks
    info = libc.mallinfo2()
    return info.arena + info.hblkhd
torch.manual_seed(0)
critic = CriticEnsemble(11, 3, (256, 256), critics=2, heads=15, prior_scale=10.0)  # hopper's
obs, action = torch.randn(40_000, 11), torch.rand(40_000, 3) * 2 - 1
before = held()
table = critic.prior_table(obs, action)
assert table.shape == (30, 40_000)
print((held() - before) / 1e9)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="a glibc allocator setting")
def test_prior_table_over_many_chunks_does_not_fragment_the_heap():
    """PEBL SAC's prior table, 79 chunks of 512 rows with the freed memory kept, must not grow
    glibc's heap by a chunk's activation (16 MB) a chunk, as it did with each chunk's result kept
    as its own block and concatenated: a 1M-row hopper run was killed at 23 GB that way.

    The heap's growth is measured (``mallinfo2``), not resident memory, which also counts the
    libraries (~0.25 GB); resident memory once read 0.91 GB in CI for the in-place table. On the
    AVX-512 machine the in-place table grew the heap 0.06-0.16 GB (10 runs; as much over 200 000
    rows: a constant, not a growth per chunk). The concatenated one grew it 1.32-1.34 GB in 2 runs
    of 15 there and 0.06-0.27 GB in the others; on the AVX2 machine it was measured at 1.57 GB
    resident (``results/speed/prior_table_heap_2026-12-24_amd_epyc.md``)."""
    import subprocess
    import sys

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PEBL_KEEP_FREED_MEMORY": "1"}
    out = subprocess.run(
        [sys.executable, "-c", PRIOR_TABLE], capture_output=True, text=True, env=env, check=True
    )
    growth_gb = float(out.stdout.split()[-1])
    assert growth_gb < 0.9, f"the heap grew {growth_gb:.2f} GB for a 40 000-row prior table"


def test_precision_auto_picks_bf16_only_where_native(monkeypatch):
    from pebl import speed

    monkeypatch.setattr(speed, "native_bf16", lambda device="cpu": False)
    assert speed.resolve_precision("auto") == "float32"
    monkeypatch.setattr(speed, "native_bf16", lambda device="cpu": True)
    assert speed.resolve_precision("auto") == "bf16"
    assert speed.resolve_precision("float32") == "float32"  # explicit choices stand
    with pytest.raises(PeblError, match="unknown precision"):
        speed.resolve_precision("fp8")
    monkeypatch.undo()
    cpuinfo = Path("/proc/cpuinfo")
    flags = cpuinfo.read_text() if cpuinfo.exists() else ""
    native = "avx512_bf16" in flags or "amx_bf16" in flags
    assert speed.native_bf16("cpu") is native


def test_chunked_table_writes_every_chunk_in_place_with_the_chunks_values():
    from pebl.speed import chunked_table

    x = torch.randn(3, 10, 2)
    seen = []

    def compute(rows):
        seen.append((rows.start, rows.stop))
        return x[:, rows] * 2

    torch.testing.assert_close(chunked_table(compute, 10, 4), x * 2, rtol=0, atol=0)
    assert seen == [(0, 4), (4, 8), (8, 10)]  # the last chunk stops at the rows
    with pytest.raises(ValueError, match="no rows"):
        chunked_table(compute, 0, 4)


@pytest.mark.parametrize(
    ("option", "tolerance"),
    [(SpeedOptions(compile=True), 1e-4), (SpeedOptions(precision="bf16"), 0.05)],
)
def test_discrete_bc_runs_its_logits_under_the_speed_options(option, tolerance):
    """BC's forward goes through ``Algorithm.fast``: compiled it is the eager update to
    reassociation, in bf16 within bfloat16's rounding, its weights float32 either way."""
    _, cfg_cls, _ = algos.lookup("bc")
    torch.manual_seed(0)
    ref = algos.build("bc", (4, 10, 10), 6, cfg_cls(hidden=(16,)))
    fast = copy.deepcopy(ref)
    fast.set_speed(option)
    batch = _minatar_batch()
    for _ in range(2):
        m_ref, m_fast = ref.update(batch), fast.update(batch)
    assert fast._fast  # the update went through the accelerated wrapper
    rel = relative_difference(last_gradients(fast), last_gradients(ref))
    assert rel < tolerance
    assert abs(float(m_fast["loss"]) / float(m_ref["loss"]) - 1) < tolerance
    assert all(p.dtype == torch.float32 for m in fast.modules() for p in m.parameters())
