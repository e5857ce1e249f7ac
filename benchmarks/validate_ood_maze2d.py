"""How well PEBL's out-of-distribution score separates maze2d data from states moved off it.

The maze2d counterpart of ``benchmarks/validate_ood.py`` (MinAtar). The score is the policy's
own: σ of the ensemble at the action it would take (what ``pebl.load_policy(...).uncertainty``
flags above its calibrated threshold). For each policy, AUROC of that score between held-in
states (drawn from the data set it was trained on) and shifted states (``[x, y, vx, vy]``):

* ``in_walls``: positions uniform inside the maze's wall squares (shrunk by 0.2 on each side:
  deeper than the particle's body can reach), velocities of held-in states;
* ``off_maze``: positions uniform in the band 1 to 3 units outside the maze's outer edge,
  velocities of held-in states;
* ``too_fast``: held-in positions with each velocity component drawn with magnitude between
  1.5 and 2 times the data's largest, random sign (a sensor or dynamics fault);
* ``held_out_rows``: other states of the same data set (a control: AUROC should be ~0.5).

AUROC 0.5 is chance, 1.0 a perfect separation. Also reports the share of each set the policy's
calibrated flag raises. Writes ``--out``:

    OMP_NUM_THREADS=1 python benchmarks/validate_ood_maze2d.py \
        --dataset data/maze2d/maze2d-umaze-v1_seed0_n1000000.hdf5 \
        --policy runs/ope-maze2d/pebl_sac/policy.pt --out results/ood/maze2d_auroc.json
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

import pebl
from pebl.data import load_hdf5
from pebl.envs.maze2d import maze_extent, wall_rectangles
from pebl.errors import PeblError, run_script
from pebl.io import write_json
from pebl.provenance import command_line, machine_info, package_versions

sys.path.insert(0, str(Path(__file__).parent))
from validate_ood import auroc  # noqa: E402


def shifted_states(held: np.ndarray, maze: str, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The shifted sets (module docstring), each as many states as ``held``."""
    n = len(held)
    walls = wall_rectangles(maze)
    box = walls[rng.integers(len(walls), size=n)]
    in_walls = rng.uniform(box[:, :2] + 0.2, box[:, 2:] - 0.2)
    x0, x1, y0, y1 = maze_extent(maze)
    side = rng.integers(4, size=n)
    depth = rng.uniform(1.0, 3.0, size=n)
    along_x, along_y = rng.uniform(x0, x1, size=n), rng.uniform(y0, y1, size=n)
    off = np.stack(
        [
            np.select([side == 0, side == 1], [x0 - depth, x1 + depth], along_x),
            np.select([side == 2, side == 3], [y0 - depth, y1 + depth], along_y),
        ],
        axis=1,
    )
    vmax = np.abs(held[:, 2:]).max()
    fast = rng.uniform(1.5, 2.0, size=(n, 2)) * vmax * rng.choice([-1.0, 1.0], size=(n, 2))
    vel = held[:, 2:]
    return {
        "in_walls": np.concatenate([in_walls, vel], 1).astype(np.float32),
        "off_maze": np.concatenate([off, vel], 1).astype(np.float32),
        "too_fast": np.concatenate([held[:, :2], fast], 1).astype(np.float32),
    }


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="the policy's maze2d training data set")
    p.add_argument("--policy", action="append", required=True, help="policy file (repeatable)")
    p.add_argument("--states", type=int, default=2000, help="per set (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="default: %(default)s")
    p.add_argument("--out", default="results/ood/maze2d_auroc.json", help="default: %(default)s")
    args = p.parse_args(argv)
    start = time.time()
    data = load_hdf5(args.dataset)
    env_id = str(data.attrs.get("env", ""))
    if not env_id.startswith("maze2d:"):
        raise PeblError(f"{args.dataset}: not a pebl maze2d data set (env {env_id!r})")
    maze = env_id.split(":", 1)[1].split("-")[0]
    rng = np.random.default_rng(args.seed)
    rows_picked = rng.choice(len(data), 2 * args.states, replace=False)
    held = data.observations[torch.from_numpy(rows_picked[: args.states])].numpy()
    control = data.observations[torch.from_numpy(rows_picked[args.states :])].numpy()
    sets = {"held_out_rows": control, **shifted_states(held, maze, rng)}
    results = []
    for path in args.policy:
        policy = pebl.load_policy(path)
        if not policy.ensemble:
            raise PeblError(f"{path}: {policy.algo} has no ensemble, so no σ to score")
        base = policy.uncertainty(held)
        row = {
            "policy": path,
            "algo": policy.algo,
            "sigma_threshold": policy.sigma_threshold,
            "sigma_held_in_mean": float(np.mean(base.std)),
            "flagged_held_in": float(np.mean(base.ood)),
            "shifts": {},
        }
        for name, states in sets.items():
            out = policy.uncertainty(states)
            row["shifts"][name] = {
                "auroc": auroc(np.asarray(base.std, np.float64), np.asarray(out.std, np.float64)),
                "flagged": float(np.mean(out.ood)),
                "sigma_mean": float(np.mean(out.std)),
            }
        results.append(row)
        print(row, flush=True)
    write_json(
        args.out,
        {
            "what": __doc__.splitlines()[0],
            "dataset": args.dataset,
            "env": env_id,
            "states_per_set": args.states,
            "seed": args.seed,
            "shifts": {
                "held_out_rows": "other rows of the same data set (control)",
                "in_walls": "positions inside wall squares shrunk by 0.2, held-in velocities",
                "off_maze": "positions 1-3 units outside the maze's outer edge, held-in velocities",
                "too_fast": "held-in positions, velocity components 1.5-2x the data's largest",
            },
            "policies": results,
            "command": command_line(),
            "versions": package_versions(),
            "machine": machine_info(),
            "wall_time_s": time.time() - start,
        },
    )
    return 0


if __name__ == "__main__":
    run_script(main)
