"""Where one algorithm's update spends its time: torch.profiler's table over repeated updates.

    python benchmarks/profile_update.py [--algo pebl_sac] [--shape maze2d] [--option compile+bf16]
                                        [--updates 20] [--threads N] [--rows 25] [--kernels]
                                        [--pause PID,...]

Same fixed batch and construction as ``bench_updates.py`` (its ``--only``/``--options`` names).
Prints the ops sorted by self CPU time, with their share of the profiled total and ms per update.
``--kernels``: each of inductor's fused C++ kernels as its own row (``graph_N_cpp_fused_*``,
inductor's ``cpp.enable_kernel_profile``; without it they are folded into their graph's
``CompiledFxGraph`` row), and matmuls split by operand shapes.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, str(Path(__file__).parent))
from bench_updates import OPTIONS, SHAPES, build_case  # noqa: E402
from common import add_pause_argument, paused  # noqa: E402

from pebl import algos  # noqa: E402
from pebl.config import parse_assignments, with_overrides  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--algo", default="pebl_sac")
    parser.add_argument("--shape", default="maze2d", choices=sorted(SHAPES))
    parser.add_argument("--option", default="compile+bf16", choices=sorted(OPTIONS))
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override, e.g. heads=15 or prior_torso=frozen",
    )
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--rows", type=int, default=25)
    parser.add_argument(
        "--kernels", action="store_true", help="one row per fused kernel, matmuls split by shapes"
    )
    add_pause_argument(parser, "while the profile runs")
    args = parser.parse_args()
    if args.kernels:
        import torch._inductor.config as inductor_config

        inductor_config.cpp.enable_kernel_profile = True
    if args.threads:
        torch.set_num_threads(args.threads)
    # the CLI's parser: each value typed by its config field
    _, config_cls, _ = algos.lookup(args.algo)
    texts = parse_assignments(args.set)
    config = with_overrides(config_cls(), texts)
    overrides = {k: getattr(config, k) for k in texts}
    algo, batch = build_case(args.algo, args.shape, overrides)
    algo.set_speed(OPTIONS[args.option])
    for _ in range(5):  # compilation and warm-up outside the profile
        algo.update(batch)
    with (
        paused(args.pause),
        profile(activities=[ProfilerActivity.CPU], record_shapes=args.kernels) as prof,
    ):
        for _ in range(args.updates):
            algo.update(batch)
    events = prof.key_averages(group_by_input_shape=args.kernels)
    total = sum(e.self_cpu_time_total for e in events)
    print(
        f"{args.algo} {args.shape} {args.option}: {total / 1e3 / args.updates:.1f} ms per "
        f"profiled update ({torch.get_num_threads()} threads)"
    )
    print(f"{'op':<60} {'share':>7} {'ms/update':>10} {'calls/update':>13}")
    for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[: args.rows]:
        ms = e.self_cpu_time_total / 1e3 / args.updates
        name = e.key
        if args.kernels and name in ("aten::bmm", "aten::mm", "aten::addmm", "aten::copy_"):
            name += " " + "x".join(str(list(sh)) for sh in e.input_shapes[:2])
        print(
            f"{name[:60]:<60} {e.self_cpu_time_total / total:>7.1%} {ms:>10.2f} "
            f"{e.count / args.updates:>13.1f}"
        )


if __name__ == "__main__":
    main()
