"""Does the learning target's penalty explain how PEBL DDQN's value on the data moves?

A one-step model of the ensemble's mean value on the data's actions, per target-network
period (``target_update_every`` steps): with the target ``r + gamma (1 - d) (mu' - C_y sigma')``
fitted each period,

    mu_{k+1} - mu_k  ~  E[r] - (1 - gamma (1 - P[d])) mu_k - gamma (1 - P[d]) C_y sigma_k

using the data's mean reward and terminal rate and the logged ``q_data_mean`` / ``sigma_data``
(it takes the value at s' to be the value on the data, so it ignores the policy's improvement
over the data's actions). The script prints the observed change per period beside the model's
with the run's C_y and with C_y = 0, every ``--every`` periods. A fall that the C_y term
predicts and the C_y = 0 model does not is the compounding penalty
(results/minatar/ablation-75k/README.md).

    M=results/minatar/thesis-steps/metrics
    python benchmarks/validate_target_drift.py \
        --metrics $M/space_invaders_pebl_ddqn_support_eps0.2_seed0.csv \
        --dataset data/minatar/space_invaders_eps0.2_seed0_n50000.hdf5
"""

from __future__ import annotations

import argparse
import csv

import numpy as np

from pebl.data.hdf5 import load_hdf5


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--metrics", required=True, help="a PEBL DDQN run's metrics.csv")
    p.add_argument("--dataset", required=True, help="the data set it trained on")
    p.add_argument("--c-y", type=float, default=1.0, help="the run's C_y")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--period", type=int, default=1000, help="target_update_every")
    p.add_argument("--every", type=int, default=10, help="print every N periods")
    args = p.parse_args()

    data = load_hdf5(args.dataset)
    reward = data.rewards.float().mean().item()
    live = args.gamma * (1.0 - data.terminals.float().mean().item())
    with open(args.metrics) as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) % args.period == 0]
    step = np.array([int(r["step"]) for r in rows])
    mu = np.array([float(r["q_data_mean"]) for r in rows])
    sigma = np.array([float(r["sigma_data"]) for r in rows])
    observed = np.diff(mu)
    without = reward - (1.0 - live) * mu[:-1]
    with_penalty = without - live * args.c_y * sigma[:-1]
    print(f"data: mean reward {reward:.4f}, gamma (1 - P[d]) {live:.4f}")
    print("step     mu      sigma   observed   model C_y   model C_y=0   (change per period)")
    for k in range(args.every - 1, len(observed), args.every):
        print(
            f"{step[k]:>6}  {mu[k]:6.2f}  {sigma[k]:6.3f}   {observed[k]:+.3f}     "
            f"{with_penalty[k]:+.3f}       {without[k]:+.3f}"
        )


if __name__ == "__main__":
    main()
