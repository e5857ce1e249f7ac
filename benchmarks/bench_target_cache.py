"""PEBL DDQN's ``cache_target`` against the target forward pass on every batch.

The cached update no longer runs the target network on the batch's s'; instead the target
network's values on the whole data set are rebuilt once per ``target_update_every`` updates.
This script times both parts on a MinAtar-shaped data set (50 000 transitions, the MinAtar
grids' size) and reports the amortised rate

    updates/s = 1 / (t_update + t_rebuild / target_update_every)

beside the plain update, eager and compiled, with the machine's 1024^3 float32 matmul rate
measured in the same run. Cases are interleaved over ``--rounds``; rows are medians.

    OMP_NUM_THREADS=1 python benchmarks/bench_target_cache.py [--seconds 8] [--rounds 3]
        [--size 50000] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from statistics import median

import torch

sys.path.insert(0, str(Path(__file__).parent))
from common import matmul_rate  # noqa: E402  (also keeps freed memory, as pebl.train does)

from pebl.algos.pebl_ddqn import PeblDDQN, PeblDDQNConfig  # noqa: E402
from pebl.data import Sampler, Transitions  # noqa: E402
from pebl.provenance import command_line, machine_info, package_versions  # noqa: E402
from pebl.speed import SpeedOptions  # noqa: E402

OBS = (4, 10, 10)  # Breakout
ACTIONS = 6


def data_set(n: int) -> Transitions:
    g = torch.Generator().manual_seed(0)
    return Transitions(
        observations=torch.rand(n, *OBS, generator=g) > 0.7,
        actions=torch.randint(ACTIONS, (n,), generator=g),
        rewards=torch.rand(n, generator=g),
        terminals=torch.rand(n, generator=g) > 0.99,
        timeouts=torch.zeros(n, dtype=torch.bool),
        next_observations=torch.rand(n, *OBS, generator=g) > 0.7,
    )


class Case:
    def __init__(self, data: Transitions, compiled: bool, cached: bool) -> None:
        self.compiled, self.cached = compiled, cached
        torch.manual_seed(0)
        self.algo = PeblDDQN(OBS, ACTIONS, PeblDDQNConfig(cache_target=cached))
        self.algo.set_speed(SpeedOptions(compile=compiled))
        self.algo.attach_data(data)
        self.sampler = Sampler(data, 256, seed=0, masks=torch.rand(len(data), 10) > 0.2)
        for _ in range(5):  # compilation, the first table
            self.algo.update(self.sampler.sample())
        self.update_s: list[float] = []
        self.rebuild_s: list[float] = []

    def time_round(self, seconds: float) -> None:
        batches = [self.sampler.sample() for _ in range(64)]
        start, calls = time.perf_counter(), 0
        while time.perf_counter() - start < seconds:
            self.algo.update(batches[calls % len(batches)])
            calls += 1
        self.update_s.append((time.perf_counter() - start) / calls)
        if self.cached:  # one rebuild of the table, as after a target update
            self.algo._target_version = None
            start = time.perf_counter()
            self.algo.cached_target(batches[0].index)
            self.rebuild_s.append(time.perf_counter() - start)

    def row(self) -> dict:
        every = self.algo.config.target_update_every
        update, rebuild = median(self.update_s), median(self.rebuild_s) if self.rebuild_s else 0.0
        return {
            "option": "compile" if self.compiled else "float32",
            "cache_target": self.cached,
            "ms_per_update": 1e3 * update,
            "rebuild_s": rebuild,
            "target_update_every": every,
            "updates_per_s": 1.0 / (update + rebuild / every),
        }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=8.0, help="timing per case per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--size", type=int, default=50_000, help="transitions in the data set")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(1)
    started = time.time()
    data = data_set(args.size)
    cases = [Case(data, c, k) for c in (False, True) for k in (False, True)]
    rates = []
    for _ in range(args.rounds):
        rates.append(matmul_rate(torch.float32, seconds=0.5))
        for case in cases:
            case.time_round(args.seconds)
    rows = [case.row() for case in cases]
    print(f"machine: {machine_info()}")
    print(f"float32 matmul (1024^3): median {median(rates):.1f} GFLOP/s over {args.rounds} rounds")
    print(
        f"{'option':<9} {'cache_target':<13} {'ms/update':>10} {'rebuild s':>10} {'updates/s':>10}"
    )
    for r in rows:
        print(
            f"{r['option']:<9} {str(r['cache_target']):<13} {r['ms_per_update']:>10.1f} "
            f"{r['rebuild_s']:>10.2f} {r['updates_per_s']:>10.2f}"
        )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "command": command_line(),
                    "size": args.size,
                    "rows": rows,
                    "matmul_gflops": rates,
                    "machine": machine_info(),
                    "versions": package_versions(),
                    "wall_time_s": time.time() - started,
                },
                indent=2,
            )
            + "\n"
        )


if __name__ == "__main__":
    main()
