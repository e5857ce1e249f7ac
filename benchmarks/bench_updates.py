"""Gradient updates per second of pebl's algorithms, beside the machine's matmul rate.

    python benchmarks/bench_updates.py [--seconds 5] [--rounds 5] [--threads N] [--device cpu]
                                       [--only pebl_sac,...] [--shapes hopper,...]
                                       [--options float32,compile,...] [--pause PID,...]

Every case (algorithm x speed option) is built and compiled first; then ``--rounds`` interleaved
rounds each measure the float32 and bfloat16 matmul rates and time every case (median of its
updates in the round), so slow drifts of this shared machine hit all cases alike. Each row
reports medians over the rounds, and its ratio to the matmul rate of the same round (median,
with the range over rounds). For each algorithm and speed option (``pebl.speed``: float32
eager = the reference; ``compile``; ``bf16``; ``compile+bf16``): updates/s, GFLOP per update
(matmuls and convolutions, counted by torch's FlopCounterMode on the eager float32 update,
forward + backward), the achieved GFLOP/s and its ratio to the float32 rate (and, for bf16
rows, to the bf16 rate), and the minor page faults per update (memory the allocator handed
back to the OS and faulted in again; see ``pebl.speed.keep_freed_memory``). Compiled rows pay
their compilation before the timing starts.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path
from statistics import median

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import (  # noqa: E402
    ALLOCATOR_TUNED,
    add_pause_argument,
    count_flops,
    matmul_rate,
    paused,
    time_per_call,
)

from pebl import algos  # noqa: E402
from pebl.data import Batch, Transitions  # noqa: E402
from pebl.provenance import machine_info  # noqa: E402
from pebl.speed import SpeedOptions  # noqa: E402

OPTIONS = {
    "float32": SpeedOptions(),
    "compile": SpeedOptions(compile=True),
    "bf16": SpeedOptions(precision="bf16"),
    "compile+bf16": SpeedOptions(compile=True, precision="bf16"),
}

BATCH = 256
# The algorithms whose updates run their network maths through ``Algorithm.fast`` (all speed
# options apply); Gaussian BC ignores the options: float32 rows only.
ACCELERATED = (
    "bc",
    "pebl_ddqn",
    "pebl_ddqn_support",
    "ddqn",
    "cql_discrete",
    "bcq",
    "pebl_sac",
    "pebl_sac_bc",
    "sac",
    "cql",
    "bcq_vae",
)
# (label, observation shape, action size): Breakout has 4 channels and the full action set of 6;
# maze2d observes (x, y, vx, vy) and acts in 2-D; halfcheetah observes 17 and acts in 6-D,
# hopper 11 and 3-D.
SHAPES = {
    "breakout": ((4, 10, 10), 6),
    "maze2d": ((4,), 2),
    "halfcheetah": ((17,), 6),
    "hopper": ((11,), 3),
}


def make_batch(shape: str, heads: int, device: str) -> Batch:
    obs_shape, actions = SHAPES[shape]
    g = torch.Generator().manual_seed(0)
    if len(obs_shape) == 3:  # MinAtar: boolean grids, discrete actions
        obs = torch.rand(BATCH, *obs_shape, generator=g) > 0.8
        next_obs = torch.rand(BATCH, *obs_shape, generator=g) > 0.8
        action = torch.randint(actions, (BATCH,), generator=g)
    else:
        obs = torch.randn(BATCH, *obs_shape, generator=g)
        next_obs = torch.randn(BATCH, *obs_shape, generator=g)
        action = torch.rand(BATCH, actions, generator=g) * 2 - 1
    return Batch(
        obs=obs.to(device),
        action=action.to(device),
        next_obs=next_obs.to(device),
        reward=torch.rand(BATCH, generator=g).to(device),
        terminal=(torch.rand(BATCH, generator=g) > 0.95).float().to(device),
        mask=(torch.rand(BATCH, heads, generator=g) < 0.8).to(device) if heads else None,
    )


def attach_data_set(algo, batch: Batch, shape: str, n: int = 50_000) -> None:
    """A 50k-transition data set holding the batch's rows at random positions, attached to the
    algorithm: PEBL DDQN with ``prior_torso=frozen`` and PEBL SAC with ``cache_data_priors``
    gather their priors from a table over it (built here, before timing) instead of
    evaluating them; PEBL DDQN with ``cache_target`` gathers its target values from a table
    over it, rebuilt every ``target_update_every`` updates as in a run; with
    ``imitation_torso=own`` its behaviour model holds out some of its
    rows and checks its loss on them every ``imitation_check_every`` updates, as in a run."""
    obs_shape, actions = SHAPES[shape]
    g = torch.Generator().manual_seed(1)
    dev = batch.obs.device
    index = torch.randperm(n, generator=g)[:BATCH].to(dev)
    if len(obs_shape) == 3:  # MinAtar
        obs = torch.rand(n, *obs_shape, generator=g).to(dev) > 0.8
        next_obs = torch.rand(n, *obs_shape, generator=g).to(dev) > 0.8
        act = torch.zeros(n, dtype=torch.long, device=dev)
    else:
        obs = torch.randn(n, *obs_shape, generator=g).to(dev)
        next_obs = torch.randn(n, *obs_shape, generator=g).to(dev)
        act = (torch.rand(n, actions, generator=g) * 2 - 1).to(dev)
        act[index] = batch.action
    obs[index], next_obs[index] = batch.obs, batch.next_obs
    data = Transitions(
        observations=obs,
        actions=act,
        rewards=torch.zeros(n),
        terminals=torch.zeros(n, dtype=torch.bool),
        timeouts=torch.zeros(n, dtype=torch.bool),
        next_observations=next_obs,
    )
    batch.index = index
    algo.attach_data(data)
    algo.update(batch)  # builds the table


#: a benchmark-only case setting (not a config field): the `own` behaviour model as it is
#: once its early stop has fired (no gradient, no Adam step; with ``cache_target`` its logits
#: come from a table), for most of a 75k run
STOPPED = "stopped_imitation"


def build_case(name: str, shape: str, overrides: dict, device: str = "cpu") -> tuple:
    """The algorithm (seed 0, eager float32) and its fixed batch for one benchmark case; the
    frozen-prior variant, cached priors or target and `own` imitation get a data set attached;
    ``stopped_imitation``: the `own` behaviour model stopped before the first update."""
    _, config_cls, _ = algos.lookup(name)
    stopped = bool(overrides.get(STOPPED))
    config = config_cls(**{k: v for k, v in overrides.items() if k != STOPPED})
    torch.manual_seed(0)
    obs_shape, actions = SHAPES[shape]
    algo = algos.build(name, obs_shape, actions, config, device=device)
    batch = make_batch(shape, getattr(config, "heads", 0), device)
    if (
        overrides.get("prior_torso") == "frozen"
        or overrides.get("cache_data_priors")
        or overrides.get("imitation_torso") == "own"
        or overrides.get("cache_target")
    ):
        if stopped:  # before the data set's first update: the table is built from the stopped G
            algo.imitation_stopped.fill_(True)
            algo.q.imitation.requires_grad_(False)
        attach_data_set(algo, batch, shape)
    return algo, batch


class Case:
    """One algorithm and speed option, built once and timed in every round."""

    def __init__(self, name: str, shape: str, overrides: dict, option: str, device: str):
        self.name, self.shape, self.overrides, self.option = name, shape, overrides, option
        self.algo, self.batch = build_case(name, shape, overrides, device)
        # eager float32: the algorithm's FLOPs
        self.flops = count_flops(lambda: self.algo.update(self.batch))
        self.algo.set_speed(OPTIONS[option])
        for _ in range(3):  # compilation and warm-up
            self.algo.update(self.batch)
        self.seconds: list[float] = []  # median seconds per update, one per round
        self.faults: list[float] = []  # minor page faults per update, one per round

    def time_round(self, seconds: float, device: str) -> float:
        calls = [0]

        def update() -> None:
            self.algo.update(self.batch)
            calls[0] += 1

        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        sec = time_per_call(update, warmup=1, seconds=seconds, device=device)
        self.faults.append((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / calls[0])
        self.seconds.append(sec)
        return sec


def summarise(case: Case, rates32: list[float], rates16: list[float]) -> dict:
    """Medians over rounds; each round's ratio is to the matmul rate measured in that round."""
    ratios = [case.flops / s / 1e9 / r for s, r in zip(case.seconds, rates32, strict=True)]
    ratios16 = [case.flops / s / 1e9 / r for s, r in zip(case.seconds, rates16, strict=True)]
    sec = median(case.seconds)
    bf16 = "bf16" in case.option
    return {
        "algo": case.name,
        "shape": case.shape,
        "option": case.option,
        **case.overrides,
        "batch": BATCH,
        "updates_per_s": 1 / sec,
        "ms_per_update": 1e3 * sec,
        "ms_per_update_rounds": [1e3 * x for x in case.seconds],
        "gflop_per_update": case.flops / 1e9,
        "achieved_gflops": case.flops / sec / 1e9,
        "ratio_to_matmul": median(ratios),
        "ratio_to_matmul_min": min(ratios),
        "ratio_to_matmul_max": max(ratios),
        "ratio_to_bf16_matmul": median(ratios16) if bf16 else None,
        "page_faults_per_update": median(case.faults),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--seconds", type=float, default=5.0, help="timing per case, spread over the rounds"
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=5,
        help="interleaved rounds: each times every case and both matmul rates",
    )
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None, help="also write the rows to this file")
    parser.add_argument("--only", default=None, help="comma-separated algorithm names")
    parser.add_argument("--shapes", default=None, help=f"comma-separated, of {', '.join(SHAPES)}")
    parser.add_argument(
        "--options",
        default=",".join(OPTIONS),
        help="speed options (Gaussian BC: float32 only)",
    )
    add_pause_argument(parser, "during the timed rounds only")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.threads:
        torch.set_num_threads(args.threads)
    options = args.options.split(",")
    cases = []
    for name, shape, o in [
        ("pebl_ddqn", "breakout", {"heads": 10}),
        ("pebl_ddqn", "breakout", {"heads": 10, "cache_target": True}),
        ("pebl_ddqn", "breakout", {"heads": 10, "prior_torso": "frozen"}),
        ("pebl_ddqn_support", "breakout", {"heads": 10}),
        ("pebl_ddqn_support", "breakout", {"heads": 10, "cache_target": True}),
        ("pebl_ddqn_support", "breakout", {"heads": 10, "imitation_torso": "own"}),
        (
            "pebl_ddqn_support",
            "breakout",
            {"heads": 10, "imitation_torso": "own", "cache_target": True},
        ),
        (
            "pebl_ddqn_support",
            "breakout",
            {"heads": 10, "imitation_torso": "own", "cache_target": True, STOPPED: True},
        ),
        ("ddqn", "breakout", {}),
        ("cql_discrete", "breakout", {}),
        ("bcq", "breakout", {}),
        ("bc", "breakout", {}),
        ("pebl_sac", "maze2d", {"heads": 15}),
        ("pebl_sac", "maze2d", {"heads": 15, "cache_data_priors": True}),
        ("pebl_sac", "maze2d", {"heads": 15, "activation": "relu"}),
        ("pebl_sac", "halfcheetah", {"heads": 15}),
        ("pebl_sac", "hopper", {"heads": 15}),
        ("pebl_sac_bc", "hopper", {"heads": 15}),
        ("sac", "maze2d", {}),
        ("cql", "maze2d", {}),
        ("bcq_vae", "maze2d", {}),
        # Table 7.2's baselines at a locomotion task's shapes
        ("sac", "hopper", {}),
        ("cql", "hopper", {}),
        ("bcq_vae", "hopper", {}),
        ("bc_gaussian", "hopper", {}),
    ]:
        opts = options if name in ACCELERATED else [x for x in options if x == "float32"]
        cases += [(name, shape, o, opt) for opt in opts]
    if args.only:
        cases = [c for c in cases if c[0] in args.only.split(",")]
    if args.shapes:
        cases = [c for c in cases if c[1] in args.shapes.split(",")]
    built = [Case(name, shape, o, opt, args.device) for name, shape, o, opt in cases]
    rates32: list[float] = []
    rates16: list[float] = []
    with paused(args.pause):
        for _ in range(args.rounds):  # interleaved: every case and both rates in every round
            rates32.append(matmul_rate(torch.float32, seconds=0.5, device=args.device))
            rates16.append(matmul_rate(torch.bfloat16, seconds=0.5, device=args.device))
            for case in built:
                case.time_round(args.seconds / args.rounds, args.device)
    rows = [summarise(case, rates32, rates16) for case in built]
    rate32, rate16 = median(rates32), median(rates16)
    print(f"machine: {machine_info(args.device)}")
    print(
        f"float32 matmul (1024^3): median {rate32:.1f} GFLOP/s over {args.rounds} rounds "
        f"({min(rates32):.0f}-{max(rates32):.0f}); bfloat16: {rate16:.1f} "
        f"({min(rates16):.0f}-{max(rates16):.0f})"
    )
    print(
        f"{'algo':<17} {'shape':<12} {'variant':<7} {'option':<13} {'updates/s':>10} {'ms':>8} "
        f"{'GFLOP/upd':>10} {'GFLOP/s':>9} {'/f32 rate':>9} {'(range)':>13} {'/bf16 rate':>10} "
        f"{'faults':>7}"
    )
    for r in rows:
        bf16 = r["ratio_to_bf16_matmul"] is not None
        variant = (
            "frozen"
            if r.get("prior_torso") == "frozen"
            else "cached"
            if r.get("cache_data_priors")
            else ("G stop" if r.get(STOPPED) else "own G+t" if r.get("cache_target") else "own G")
            if r.get("imitation_torso") == "own"
            else "target"
            if r.get("cache_target")
            else r.get("activation", "")
        )
        print(
            f"{r['algo']:<17} {r['shape']:<12} {variant:<7} "
            f"{r['option']:<13} {r['updates_per_s']:>10.2f} "
            f"{r['ms_per_update']:>8.2f} {r['gflop_per_update']:>10.3f} "
            f"{r['achieved_gflops']:>9.1f} {r['ratio_to_matmul']:>9.1%} "
            f"{r['ratio_to_matmul_min']:>6.1%}-{r['ratio_to_matmul_max']:<6.1%} "
            + (f"{r['ratio_to_bf16_matmul']:>10.1%}" if bf16 else f"{'':>10}")
            + f" {r['page_faults_per_update']:>7.0f}"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "matmul_gflops_f32": rate32,
                    "matmul_gflops_bf16": rate16,
                    "rows": rows,
                    "matmul_gflops_f32_rounds": rates32,
                    "matmul_gflops_bf16_rounds": rates16,
                    "rounds": args.rounds,
                    "machine": machine_info(args.device),
                    "torch": torch.__version__,
                    "allocator_tuned": ALLOCATOR_TUNED,
                    "seconds": args.seconds,
                    "command": " ".join(sys.argv),
                    "paused_during_timing": args.pause or None,
                    "finished": time.strftime("%Y-%m-%d %H:%M:%S"),
                    "wall_time_s": time.perf_counter() - start,
                },
                indent=2,
            )
        )


if __name__ == "__main__":
    main()
