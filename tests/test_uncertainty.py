"""Contracts of the uncertainty estimators, their scores, and the two-cluster study."""

from __future__ import annotations

import argparse
import itertools
import json

import numpy as np
import pytest
import torch

from pebl.errors import PeblError
from pebl.nets.ensemble import RandomizedPriorEnsemble
from pebl.uncertainty import (
    MCDropout,
    OrthonormalCertificates,
    PriorEnsemble,
    UncertaintyEstimator,
    auroc,
    masked_ensemble_loss,
    rankdata,
    spearman,
)
from pebl.uncertainty.two_cluster import (
    TwoClusterSpec,
    grid,
    make_two_cluster,
    nearest_distance,
    regions,
    score_uncertainty,
    target_function,
)

torch.set_num_threads(1)
SMALL = {"hidden": (16, 16), "steps": 30}


def _data(n: int = 40, out: int | None = None):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(n, 2, generator=g) * 2 - 1
    y = torch.sin(3 * x[:, 0]) + x[:, 1]
    if out is not None:
        y = torch.stack([y * (k + 1) for k in range(out)], 1)
    return x, y


def _estimators(seed: int = 0):
    return [
        MCDropout(rate=0.2, passes=8, seed=seed, **SMALL),
        PriorEnsemble(heads=4, beta=3.0, seed=seed, **SMALL),
        OrthonormalCertificates(certificates=4, lam=1.0, seed=seed, **SMALL),
    ]


@pytest.mark.parametrize("idx", [0, 1, 2])
def test_shapes_1d_and_multi_output_targets(idx):
    x, y = _data()
    x_new = torch.randn(7, 2)
    est = _estimators()[idx].fit(x, y)
    assert isinstance(est, UncertaintyEstimator)
    mean, u = est.predict(x_new)
    assert mean.shape == (7,) and u.shape == (7,)
    assert torch.isfinite(mean).all() and (u >= 0).all()
    x, y2 = _data(out=3)
    est = _estimators()[idx].fit(x, y2)
    mean, u = est.predict(x_new)
    assert mean.shape == (7, 3)
    assert u.shape == ((7,) if idx == 2 else (7, 3))


def test_one_dimensional_inputs_and_numpy_arrays_are_accepted():
    x = np.linspace(-1, 1, 30)
    y = np.sin(x)
    mean, std = PriorEnsemble(heads=3, **SMALL).fit(x, y).predict(np.array([0.0, 5.0]))
    assert mean.shape == (2,) and std.shape == (2,)


@pytest.mark.parametrize("idx", [0, 1, 2])
def test_same_seed_same_numbers_other_seed_other_numbers(idx):
    x, y = _data()
    x_new = torch.randn(5, 2)
    torch.manual_seed(123)  # the caller's global RNG state must not matter
    a = _estimators(seed=3)[idx].fit(x, y).predict(x_new)
    torch.manual_seed(999)
    b = _estimators(seed=3)[idx].fit(x, y).predict(x_new)
    c = _estimators(seed=4)[idx].fit(x, y).predict(x_new)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[1], c[1])


def test_fit_leaves_the_global_rng_alone():
    x, y = _data()
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    MCDropout(passes=4, **SMALL).fit(x, y).predict(x)
    assert torch.equal(torch.rand(3), expected)


def test_prior_ensemble_uses_the_shared_block_and_its_priors_stay_frozen():
    x, y = _data()
    short = PriorEnsemble(heads=4, beta=10.0, seed=1, hidden=(16, 16), steps=1).fit(x, y)
    long = PriorEnsemble(heads=4, beta=10.0, seed=1, hidden=(16, 16), steps=40).fit(x, y)
    assert isinstance(long.net, RandomizedPriorEnsemble)
    for p in long.net.prior.parameters():
        assert not p.requires_grad and p.grad is None
    # Same seed, same initial prior: 40 steps of training did not move it ...
    for p_short, p_long in zip(
        short.net.prior.parameters(), long.net.prior.parameters(), strict=True
    ):
        assert torch.equal(p_short, p_long)
    # ... while the trainable heads did move.
    moved = [
        not torch.equal(a, b)
        for a, b in zip(
            short.net.trainable.parameters(), long.net.trainable.parameters(), strict=True
        )
    ]
    assert all(moved)
    assert long.net.beta == 10.0


def test_bootstrap_masks_are_per_point_and_head_and_fixed():
    x, y = _data(n=400)
    est = PriorEnsemble(heads=5, mask_prob=0.8, seed=2, hidden=(8,), steps=2).fit(x, y)
    m = est.masks
    assert m.shape == (400, 5) and m.dtype == torch.bool  # [points, heads]
    assert abs(m.float().mean().item() - 0.8) < 0.05
    again = PriorEnsemble(heads=5, mask_prob=0.8, seed=2, hidden=(8,), steps=9).fit(x, y)
    assert torch.equal(m, again.masks)  # drawn once, from the seed, independent of training


def test_masked_loss_normalises_each_point_by_its_active_heads():
    loss = torch.tensor([[1.0, 2.0, 3.0], [3.0, 4.0, 5.0]])  # [H=2, B=3]
    masks = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]).t().bool()  # [B, H]
    # point 0: (1 + 3) / 2 = 2; point 1: 4 / 1 = 4; point 2: no active head -> 0
    expected = (4.0 / (2 + 1e-7) + 4.0 / (1 + 1e-7) + 0.0) / 3
    got = masked_ensemble_loss(loss, masks)
    assert got.item() == pytest.approx(expected, rel=1e-5)
    all_heads = torch.ones(3, 2, dtype=torch.bool)
    assert masked_ensemble_loss(loss, all_heads).item() == pytest.approx(3.0, rel=1e-5)


def test_std_is_unbiased_over_heads_and_passes():
    x, y = _data()
    ens = PriorEnsemble(heads=4, **SMALL).fit(x, y)
    heads = ens.predict_heads(x[:6])
    mean, std = ens.predict(x[:6])
    assert torch.allclose(std, heads.std(0, correction=1))
    assert torch.allclose(mean, heads.mean(0))
    drop = MCDropout(passes=6, **SMALL).fit(x, y)
    samples = drop.predict_samples(x[:6])[..., 0]
    assert samples.shape == (6, 6)
    assert torch.allclose(drop.predict(x[:6])[1], samples.std(0, correction=1))


def test_certificates_are_near_orthonormal_and_small_on_the_data():
    x = torch.linspace(-1, 1, 64)[:, None]
    y = torch.sin(3 * x[:, 0])
    est = OrthonormalCertificates(
        certificates=4, lam=1.0, hidden=(32, 32), steps=200, certificate_steps=400, seed=0
    ).fit(x, y)
    w = est.cert.weight
    assert torch.linalg.matrix_norm(w @ w.T - torch.eye(4)).item() < 0.5
    assert est.certificate_loss_history[-1] < est.certificate_loss_history[0]
    _, u_in = est.predict(x)
    _, u_far = est.predict(torch.tensor([[6.0], [-6.0]]))
    assert u_far.min() > u_in.mean()


def test_bad_input_is_one_line_pebl_error():
    x, y = _data()
    with pytest.raises(PeblError, match="before fit"):
        MCDropout(**SMALL).predict(x)
    with pytest.raises(PeblError, match="rows"):
        PriorEnsemble(heads=2, **SMALL).fit(x, y[:-1])
    with pytest.raises(PeblError, match="NaN"):
        PriorEnsemble(heads=2, **SMALL).fit(x, torch.full_like(y, float("nan")))
    with pytest.raises(PeblError, match="dropout rate"):
        MCDropout(rate=1.0)
    with pytest.raises(PeblError, match="heads"):
        PriorEnsemble(heads=1)
    with pytest.raises(PeblError, match="features"):
        PriorEnsemble(heads=2, **SMALL).fit(x, y).predict(torch.zeros(3, 5))


def test_spearman_ties_and_constants():
    assert spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert spearman([1, 2, 2, 3], [1, 2, 3, 4]) == pytest.approx(0.9486833, abs=1e-6)
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3]))


def test_rankdata_auroc_spearman_against_brute_force():
    assert rankdata([3.0, 1.0, 3.0, 2.0]).tolist() == [3.5, 1.0, 3.5, 2.0]
    assert auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
    assert auroc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
    assert auroc([0.5, 0.5, 0.5, 0.5], [0, 1, 0, 1]) == 0.5
    rng = np.random.default_rng(0)
    s = rng.integers(0, 5, 60).astype(float)  # many ties
    lab = rng.random(60) < 0.4
    pos, neg = s[lab], s[~lab]
    brute = np.mean(
        [1.0 if p > q else 0.5 if p == q else 0.0 for p, q in itertools.product(pos, neg)]
    )
    assert auroc(s, lab) == pytest.approx(brute)
    a, b = rng.random(50), rng.random(50)
    ra, rb = rankdata(a), rankdata(b)
    assert spearman(a, b) == pytest.approx(np.corrcoef(ra, rb)[0, 1])
    assert spearman(a, np.exp(a)) == pytest.approx(1.0)
    with pytest.raises(PeblError):
        auroc([0.1, 0.2], [1, 1])


def test_two_cluster_data_regions_and_scores():
    spec = TwoClusterSpec()
    x, y = make_two_cluster(7, spec)
    x2, y2 = make_two_cluster(7, spec)
    assert x.shape == (200, 1) and y.shape == (200,)
    assert torch.equal(x, x2) and torch.equal(y, y2)
    n = spec.n_per_cluster
    assert ((x[:n] >= -3) & (x[:n] <= -1)).all() and ((x[n:] >= 1) & (x[n:] <= 3)).all()
    assert torch.allclose(y[:n], target_function(x[:n, 0]), atol=1e-5)  # clean: no noise
    resid = y[n:] - target_function(x[n:, 0])
    assert 0.35 < resid.std().item() < 0.65
    g = grid(spec)
    r = regions(g, spec)
    assert not (r["in_cluster"] & r["ood"]).any()
    assert r["gap"].any() and r["edge"].any()
    assert g[r["gap"]].min() == pytest.approx(-0.5) and g[r["gap"]].max() == pytest.approx(0.5)
    # An oracle uncertainty (the distance to the data) separates perfectly.
    dist = nearest_distance(g, x.numpy())
    s = score_uncertainty(dist, x.numpy(), spec)
    assert s["auroc"] == 1.0 and s["rank_corr"] == pytest.approx(1.0)
    with pytest.raises(PeblError):
        TwoClusterSpec(clean=(-3.0, 0.9))


def test_quick_study_writes_metrics_and_figures(tmp_path):
    from pebl.experiments import two_cluster

    parser = argparse.ArgumentParser()
    two_cluster.add_arguments(parser)
    args = parser.parse_args(
        ["--quick", "--out", str(tmp_path), "--rates", "0.2", "--betas", "0,10"]
    )
    assert two_cluster.main(args) == 0
    doc = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("command", "argv", "config", "seeds", "versions", "machine", "wall_time_s"):
        assert key in doc
    res = doc["results"]
    assert set(res) == {"dropout", "ensemble", "certificates"}
    assert set(res["ensemble"]) == {"beta=0", "beta=10"}
    for metric in ("auroc", "noise_ratio", "rank_corr"):
        m = res["ensemble"]["beta=10"][metric]
        assert len(m["per_seed"]) == 2 and m["min"] <= m["mean"] <= m["max"]
    for name in ("data.png", "dropout.png", "ensemble.png", "certificates.png", "table.md"):
        assert (tmp_path / name).stat().st_size > 0
