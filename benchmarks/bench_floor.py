"""How fast could an update be on this machine? Its matmuls alone, replayed at their own shapes.

    python benchmarks/bench_floor.py [--only pebl_sac,pebl_ddqn] [--seconds 4] [--threads N]
                                     [--json out.json]

For each case, one eager update (float32, and bf16 autocast: the matmuls a ``compile+bf16``
update runs are the same ones, fused or not) is traced below autograd and autocast with a
``TorchDispatchMode``. Every matmul and convolution it calls (``mm``, ``addmm``, ``bmm``,
``baddbmm``, ``convolution``, ``convolution_backward``) is then replayed alone, in order, on
tensors of the same shapes, strides and dtypes, sharing storage where the update's operands did,
and the sequence is timed (median over ``--seconds``); each call is also timed alone, repeated,
with its operands hot in cache ("warm"), a lower bound still. The sequence's time is a floor
for the update: no fusion or scheduling of the other work can make the update faster than the
matmuls it must do, at the shapes it does them. The script prints it with the ceiling it puts
on the ratio to the 1024^3 float32 matmul rate (the ratio ``bench_updates.py`` reports), the
whole update's time for comparison, and the machine's measured copy bandwidth for 1-32 MB
tensors (the size of one ensemble activation), which bounds the elementwise work (bias, ELU,
prior additions, casts, Adam) that the matmul floor leaves out.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, str(Path(__file__).parent))
from bench_updates import OPTIONS, SHAPES, attach_data_set, make_batch  # noqa: E402
from common import count_flops, matmul_rate, time_per_call  # noqa: E402

from pebl import algos  # noqa: E402
from pebl.provenance import machine_info  # noqa: E402

aten = torch.ops.aten
MATMULS = {aten.mm.default, aten.addmm.default, aten.bmm.default, aten.baddbmm.default,
           aten.convolution.default, aten.convolution_backward.default}
CASES = [("pebl_sac", "maze2d", {"heads": 15}), ("pebl_sac", "halfcheetah", {"heads": 15}),
         ("pebl_ddqn", "breakout", {"heads": 10}), ("sac", "maze2d", {})]


class MatmulTrace(TorchDispatchMode):
    """Records (op, args, kwargs) of every matmul-like call, tensors kept as metadata only."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in MATMULS:
            def meta(x):
                if isinstance(x, torch.Tensor):  # the storage's address: its reuse is kept
                    s = x.untyped_storage()
                    return ("tensor", tuple(x.shape), tuple(x.stride()), x.dtype,
                            (s.data_ptr(), s.nbytes(), x.storage_offset()))
                if isinstance(x, (list, tuple)):
                    return type(x)(meta(v) for v in x)
                return x
            self.calls.append((func, meta(list(args)), {k: meta(v) for k, v in kwargs.items()}))
        return func(*args, **kwargs)


def materialise(x, storages: dict):
    """Tensors in place of the recorded metadata (random values, same shapes, strides and
    dtypes). Tensors that shared a storage address in the update share one here, so the
    replay touches as much distinct memory as the update did (weights read by several calls,
    buffers the allocator handed out again), not one fresh buffer per operand."""
    if isinstance(x, tuple) and len(x) == 5 and x[0] == "tensor":
        _, shape, stride, dtype, (ptr, nbytes, offset) = x
        key = (ptr, nbytes, dtype)
        if key not in storages:
            n = max(nbytes // dtype.itemsize, 1)
            storages[key] = (torch.randn(n).to(dtype) if dtype.is_floating_point
                             else torch.zeros(n, dtype=dtype))
        return storages[key].as_strided(shape, stride, offset)
    if isinstance(x, list):
        return [materialise(v, storages) for v in x]
    if isinstance(x, tuple):
        return tuple(materialise(v, storages) for v in x)
    return x


def copy_bandwidth(megabytes: int, seconds: float = 0.5) -> float:
    """GB/s moved (read + write) by a float32 copy of a tensor of this size (best timing)."""
    a = torch.randn(megabytes * 2**20 // 4)
    b = torch.empty_like(a)
    t = time_per_call(lambda: b.copy_(a), warmup=3, seconds=seconds)
    return 2 * megabytes / 1024 / t


def floor_case(name: str, shape: str, overrides: dict, option: str, seconds: float,
               show_calls: bool = False) -> dict:
    _, config_cls, _ = algos.lookup(name)
    config = config_cls(**overrides)
    torch.manual_seed(0)
    obs_shape, actions = SHAPES[shape]
    algo = algos.build(name, obs_shape, actions, config)
    batch = make_batch(shape, getattr(config, "heads", 0), "cpu")
    if overrides.get("prior_torso") == "frozen":
        attach_data_set(algo, batch, shape)
    flops = count_flops(lambda: algo.update(batch))  # the eager float32 update's FLOPs
    eager = OPTIONS["bf16" if "bf16" in option else "float32"]
    algo.set_speed(eager)
    algo.update(batch)
    trace = MatmulTrace()
    with trace:
        algo.update(batch)
    storages: dict = {}
    calls = [(f, materialise(a, storages), materialise(k, storages)) for f, a, k in trace.calls]

    def replay() -> None:
        for f, a, k in calls:
            f(*a, **k)

    floor = time_per_call(replay, seconds=seconds)
    warm = 0.0  # each call repeated on its own: operands hot in cache
    for f, a, k in calls:
        t = time_per_call(lambda f=f, a=a, k=k: f(*a, **k), warmup=2, seconds=0.1)
        warm += t
        if show_calls:
            shapes = [(tuple(x.shape), str(x.dtype)[6:], "contig" if x.is_contiguous() else
                       f"strides {x.stride()}") for x in a if isinstance(x, torch.Tensor)]
            print(f"  {1e3 * t:7.2f} ms  {f.__name__:<28} {shapes}")
    algo.set_speed(OPTIONS[option])
    whole = time_per_call(lambda: algo.update(batch), seconds=seconds)
    return {"algo": name, "shape": shape, "option": option, **overrides,
            "matmul_calls": len(calls), "gflop_per_update": flops / 1e9,
            "matmul_floor_ms": 1e3 * floor, "matmul_warm_floor_ms": 1e3 * warm,
            "update_ms": 1e3 * whole,
            "matmul_share_of_update": floor / whole}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--only", default=None, help="comma-separated algorithm names")
    parser.add_argument("--options", default="compile,compile+bf16",
                        help="the option whose whole update is timed beside each floor")
    parser.add_argument("--json", default=None)
    parser.add_argument("--calls", action="store_true", help="print each matmul's time")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    cases = [c for c in CASES if not args.only or c[0] in args.only.split(",")]
    rows = [floor_case(n, s, o, opt, args.seconds, args.calls)
            for n, s, o in cases for opt in args.options.split(",")]
    rate32 = matmul_rate(torch.float32)
    rate16 = matmul_rate(torch.bfloat16)
    bandwidth = {mb: copy_bandwidth(mb) for mb in (1, 4, 8, 32)}
    print(f"machine: {machine_info('cpu')}, {torch.get_num_threads()} threads")
    print(f"float32 matmul (1024^3): {rate32:.1f} GFLOP/s; bfloat16: {rate16:.1f} GFLOP/s")
    print("copy bandwidth (read + write): "
          + ", ".join(f"{mb} MB {gbs:.1f} GB/s" for mb, gbs in bandwidth.items()))
    print(f"{'algo':<10} {'shape':<12} {'option':<13} {'matmuls':>8} {'seq ms':>7} "
          f"{'warm ms':>8} {'max upd/s':>10} {'max /f32':>9} {'update ms':>10} {'upd/s':>7} "
          f"{'/f32':>7} {'matmul share':>12}")
    for r in rows:
        gflops = r["gflop_per_update"]
        r["max_updates_per_s"] = 1e3 / r["matmul_floor_ms"]
        r["max_ratio_to_f32_matmul"] = gflops / (r["matmul_floor_ms"] / 1e3) / rate32
        r["ratio_to_f32_matmul"] = gflops / (r["update_ms"] / 1e3) / rate32
        print(f"{r['algo']:<10} {r['shape']:<12} {r['option']:<13} {r['matmul_calls']:>8} "
              f"{r['matmul_floor_ms']:>7.1f} {r['matmul_warm_floor_ms']:>8.1f} "
              f"{r['max_updates_per_s']:>10.1f} {r['max_ratio_to_f32_matmul']:>9.1%} "
              f"{r['update_ms']:>10.1f} {1e3 / r['update_ms']:>7.1f} "
              f"{r['ratio_to_f32_matmul']:>7.1%} {r['matmul_share_of_update']:>12.1%}")
    print("seq: the update's matmuls replayed in order (its floor: max upd/s, max /f32); "
          "warm: the sum of each one timed alone, operands hot in cache")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "matmul_gflops_f32": rate32, "matmul_gflops_bf16": rate16,
            "copy_gbs": bandwidth, "threads": torch.get_num_threads(), "rows": rows,
            "machine": machine_info("cpu"), "command": " ".join(sys.argv)}, indent=2))


if __name__ == "__main__":
    main()
