"""Train d3rlpy's CQL, SAC, BCQ and BC on one of pebl's HDF5 data sets (the public-baseline check).

Runs in a separate virtual environment with d3rlpy (it pins gymnasium 1.0.0, pebl 1.4.0):

    python3 -m venv /work/d3rlpy-venv
    /work/d3rlpy-venv/bin/pip install torch==2.13.0 d3rlpy==2.8.1
    OMP_NUM_THREADS=1 /work/d3rlpy-venv/bin/python benchmarks/public_baselines/train_d3rlpy.py \
        --dataset data/maze2d/maze2d-umaze-v1_seed0_n1000000.hdf5 --algo cql --steps 30000 \
        --seed 0 --out runs/public_baselines/maze2d-umaze_cql_seed0

Each algorithm runs with d3rlpy's own defaults (``CQLConfig()`` etc., printed into
``settings.json``), so the check compares pebl against the library as a user gets it.

Resumable: every ``--checkpoint-every`` steps (default 1 000) the networks and optimizers
(d3rlpy's ``save_model``, ``checkpoint-<step>.d3``), then the step count, the run's arguments
and the numpy and torch random states (``progress.npz``, replaced last) are written to
``--out``; rerunning the same command resumes from there, so a killed run loses at most that
many steps, and a directory holding another run's checkpoint is refused. A resumed run draws
the same batches as one never stopped. The mean losses of each chunk go to ``losses.csv``. The
trained policy is saved as TorchScript (``policy.pt``: observation -> deterministic action);
``evaluate_d3rlpy.py`` (in pebl's environment) evaluates it on pebl's environment with pebl's
evaluation seeds and writes the result file. Nothing here is part of the pebl package.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import time
from pathlib import Path

import d3rlpy
import h5py
import numpy as np
import torch

CONFIGS = {
    "cql": d3rlpy.algos.CQLConfig,
    "sac": d3rlpy.algos.SACConfig,
    "bcq": d3rlpy.algos.BCQConfig,
    "bc": d3rlpy.algos.BCConfig,
}


def load(path: str) -> d3rlpy.dataset.MDPDataset:
    """pebl's HDF5 (D4RL key names) as a d3rlpy data set; episodes end at terminals/timeouts."""
    with h5py.File(path, "r") as f:
        obs = f["observations"][:].astype(np.float32)
        actions = f["actions"][:].astype(np.float32)
        rewards = f["rewards"][:].astype(np.float32)
        terminals = f["terminals"][:].astype(np.float32)
        timeouts = f["timeouts"][:].astype(np.float32)
    timeouts[-1] = 1.0 if terminals[-1] == 0 else timeouts[-1]  # close the last episode
    return d3rlpy.dataset.MDPDataset(obs, actions, rewards, terminals, timeouts=timeouts)


def save_progress(out: Path, algo, step: int, wall: float, run: dict) -> None:
    """The checkpoint: networks + optimizers to ``checkpoint-<step>.d3``, then
    ``progress.npz`` (the step, that file's name, the run's arguments, the random states),
    replaced last: a kill at any point leaves a consistent pair. Older model files go last."""
    model = out / f"checkpoint-{step}.d3"
    algo.save_model(str(out / f"{model.name}.tmp"))
    os.replace(out / f"{model.name}.tmp", model)
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    with open(out / "progress.npz.tmp", "wb") as f:
        np.savez(
            f,
            step=step,
            wall=wall,
            model=model.name,
            run=json.dumps(run, sort_keys=True),
            np_keys=keys,
            np_pos=pos,
            np_has_gauss=has_gauss,
            np_cached=cached,
            torch_rng=torch.get_rng_state().numpy(),
        )
    os.replace(out / "progress.npz.tmp", out / "progress.npz")
    for old in out.glob("checkpoint-*.d3"):
        if old != model:
            old.unlink()


def load_progress(out: Path, algo, run: dict) -> tuple[int, float]:
    """Restore a checkpoint written by :func:`save_progress`; (0, 0.0) if there is none."""
    if not (out / "progress.npz").exists():
        return 0, 0.0
    with np.load(out / "progress.npz") as p:
        stored = json.loads(str(p["run"]))
        if stored != run:
            raise SystemExit(f"{out}: holds another run ({stored}); use another --out")
        algo.load_model(str(out / str(p["model"])))
        np.random.set_state(
            (
                "MT19937",
                p["np_keys"],
                int(p["np_pos"]),
                int(p["np_has_gauss"]),
                float(p["np_cached"]),
            )
        )
        torch.set_rng_state(torch.from_numpy(p["torch_rng"]))
        step, wall = int(p["step"]), float(p["wall"])
    algo._grad_step = step  # what d3rlpy's own loop would have counted
    return step, wall


def keep_losses_to(path: Path, step: int) -> None:
    """Drop the rows of ``losses.csv`` past ``step`` (a chunk that will be redone), atomically."""
    if not path.exists():
        return
    with path.open() as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
    with open(f"{path}.tmp", "w", newline="") as f:
        if rows:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    os.replace(f"{path}.tmp", path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True)
    p.add_argument("--algo", choices=list(CONFIGS), required=True)
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--checkpoint-every", type=int, default=1_000)
    args = p.parse_args()
    if args.steps <= 0 or args.checkpoint_every <= 0:
        p.error("--steps and --checkpoint-every must be > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = {"algo": args.algo, "dataset": args.dataset, "steps": args.steps, "seed": args.seed}
    if (out / "policy.pt").exists() and (out / "settings.json").exists():
        settings = json.loads((out / "settings.json").read_text())
        done = {k: settings.get(k) for k in ("algo", "dataset", "seed")}
        done["steps"] = settings.get("gradient_steps")
        if done != run:
            raise SystemExit(f"{out}: holds another finished run ({done}); use another --out")
        print(f"{out}: finished")
        return
    d3rlpy.seed(args.seed)
    torch.set_num_threads(1)
    dataset = load(args.dataset)
    config = CONFIGS[args.algo]()
    algo = config.create(device="cpu:0")
    algo.build_with_dataset(dataset)
    done, wall_before = load_progress(out, algo, {k: run[k] for k in ("algo", "dataset", "seed")})
    losses_path = out / "losses.csv"
    keep_losses_to(losses_path, done)
    start = time.time()
    while done < args.steps:
        chunk = min(args.checkpoint_every, args.steps - done)
        results = algo.fit(
            dataset,
            n_steps=chunk,
            n_steps_per_epoch=chunk,
            experiment_name="fit",
            with_timestamp=False,
            show_progress=False,
            save_interval=10**9,
            logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        )
        done += chunk
        row = {"step": done, **{k: float(v) for k, v in results[-1][1].items()}}
        new_file = not losses_path.exists() or losses_path.stat().st_size == 0
        with losses_path.open("a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            if new_file:
                writer.writeheader()
            writer.writerow(row)
        save_progress(
            out,
            algo,
            done,
            wall_before + time.time() - start,
            {k: run[k] for k in ("algo", "dataset", "seed")},
        )
    wall = wall_before + time.time() - start
    algo.save_policy(str(out / "policy.tmp.pt"))  # the suffix tells d3rlpy: TorchScript
    os.replace(out / "policy.tmp.pt", out / "policy.pt")
    (out / "settings.json.tmp").write_text(
        json.dumps(
            {
                "library": "d3rlpy",
                "version": d3rlpy.__version__,
                "algo": args.algo,
                "config": json.loads(config.serialize()),
                "dataset": args.dataset,
                "gradient_steps": args.steps,
                "seed": args.seed,
                "checkpoint_every": args.checkpoint_every,
                "wall_time_s": wall,
                "torch": torch.__version__,
                "machine": platform.processor() or platform.machine(),
            },
            indent=2,
        )
        + "\n"
    )
    os.replace(out / "settings.json.tmp", out / "settings.json")  # last: marks it finished


if __name__ == "__main__":
    main()
