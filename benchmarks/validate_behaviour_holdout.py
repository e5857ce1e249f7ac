"""Does the support filter's behaviour model memorise the logged actions, and when?

Trains the network that ``imitation_torso = "own"`` gives PEBL DDQN's behaviour model G (a
torso and an MLP, ``pebl.nets.qnets.QNetwork``) alone, with G's loss (cross-entropy on the
data's actions plus ``imitation_regulariser`` times the mean squared logit), Adam and
gradient clipping as in PEBL DDQN, on every row but the held-out ones
(``imitation_heldout_rows``, the split the algorithm uses). Every ``--every`` steps it prints
the cross-entropy on the training rows (a fixed sample of as many rows as are held out) and
on the held-out rows, beside the entropy of the behaviour policy that made the data when the
data set is epsilon-greedy from a deterministic expert (the least cross-entropy any model
can have in expectation: below it on the training rows, G is memorising), and the step at
which the early stop (``imitation_check_every``, ``imitation_patience``) would stop G.

    python benchmarks/validate_behaviour_holdout.py \
        --dataset data/minatar/space_invaders_eps0.8_seed0_n50000.hdf5 --steps 20000
"""

from __future__ import annotations

import argparse
import math
import time

import torch
import torch.nn.functional as F

from pebl.algos.base import adam, clip_and_step
from pebl.algos.pebl_ddqn import PeblDDQNSupportConfig, imitation_heldout_rows
from pebl.data.hdf5 import load_hdf5
from pebl.nets.qnets import QNetwork


def behaviour_entropy(epsilon: float, n_actions: int) -> float:
    """Entropy (nats) of epsilon-greedy over ``n_actions`` around a deterministic action."""
    greedy, other = 1.0 - epsilon + epsilon / n_actions, epsilon / n_actions
    terms = [greedy] + [other] * (n_actions - 1)
    return -sum(p * math.log(p) for p in terms if p > 0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataset", required=True, help="a pebl MinAtar data set (HDF5)")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--every", type=int, default=1000, help="print every N steps")
    p.add_argument("--n-actions", type=int, default=6, help="MinAtar's full action set")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    cfg = PeblDDQNSupportConfig(imitation_torso="own")
    torch.manual_seed(args.seed)
    data = load_hdf5(args.dataset)
    n = len(data)
    held = imitation_heldout_rows(n, cfg.imitation_holdout)
    keep = torch.ones(n, dtype=torch.bool)
    keep[held] = False
    train = keep.nonzero().squeeze(1)
    probe = train[torch.randperm(len(train), generator=torch.Generator().manual_seed(1))]
    probe = probe[: len(held)]
    net = QNetwork(data.obs_shape, args.n_actions, cfg.hidden)
    params = list(net.parameters())
    opt = adam(params, lr=cfg.learning_rate)
    sampler = torch.Generator().manual_seed(args.seed)

    @torch.no_grad()
    def cross_entropy(rows: torch.Tensor) -> float:
        return F.cross_entropy(net(data.observations[rows]), data.actions[rows]).item()

    epsilon = data.attrs.get("epsilon")
    floor = behaviour_entropy(float(epsilon), args.n_actions) if epsilon is not None else None
    print(
        f"{args.dataset}: {n} transitions, {len(held)} held out; epsilon {epsilon}, "
        f"behaviour entropy {floor if floor is None else round(floor, 3)} nats; "
        f"check every {cfg.imitation_check_every}, patience {cfg.imitation_patience}"
    )
    best, bad, stopped_at, start = math.inf, 0, None, time.time()
    for step in range(1, args.steps + 1):
        rows = train[torch.randint(len(train), (cfg.batch_size,), generator=sampler)]
        logits = net(data.observations[rows])
        loss = F.cross_entropy(logits, data.actions[rows])
        loss = loss + cfg.imitation_regulariser * logits.pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        clip_and_step(opt, params, cfg.grad_clip)
        if stopped_at is None and step % cfg.imitation_check_every == 0:
            value = cross_entropy(held)
            if value < best:
                best, bad = value, 0
            else:
                bad += 1
                if bad >= cfg.imitation_patience:
                    stopped_at = step
        if step % args.every == 0:
            stop = f"  (the early stop has stopped G at {stopped_at})" if stopped_at else ""
            print(
                f"step {step:>6}  train {cross_entropy(probe):.3f}  held-out "
                f"{cross_entropy(held):.3f}  best {best:.3f}{stop}  {time.time() - start:.0f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
