"""MC Dropout / Deep Ensemble clustering: hand-worked k-means, dropout on/off, identical members."""

import copy

import pytest
import torch

from model.features import FeatureConfig, build_features, collate
from model.hivt import HiVT, ModelConfig
from model.sampling import (
    cluster_candidates,
    ensemble_predict,
    kmeans_trajectories,
    mc_dropout_outputs,
    mc_dropout_predict,
)
from tests.helpers import make_scenario


def _hand_candidates():
    # one agent, T = 1 step, N = 2 sources x 3 modes = 6 candidates
    pts = [
        (0, 0),
        (10, 0),
        (0, 2),  # source A, probabilities .5 .3 .2
        (0, 1),
        (10, 2),
        (1, 0),
    ]  # source B, probabilities .6 .3 .1
    cand = torch.tensor(pts, dtype=torch.float64).view(1, 6, 1, 2)
    pi = torch.tensor([[0.5, 0.3, 0.2, 0.6, 0.3, 0.1]], dtype=torch.float64)
    return cand, pi


def test_kmeans_hand_worked_means_shares_variance():
    cand, pi = _hand_candidates()
    res = cluster_candidates(cand, pi, k=2, num_sources=2)
    # init: first centre = highest-probability candidate (0,1); the farthest from it is (10,0)
    # (tie with (10,2) -> lower index) -> cluster 0 = the four near the origin, cluster 1 = the two at x=10
    assert res.assign[0].tolist() == [0, 1, 0, 0, 1, 0]
    # cluster means: {(0,0),(0,2),(0,1),(1,0)} -> (0.25, 0.75); {(10,0),(10,2)} -> (10, 1)
    torch.testing.assert_close(
        res.loc[0, :, 0], torch.tensor([[0.25, 0.75], [10.0, 1.0]], dtype=torch.float64)
    )
    # probability shares: (.5 + .2 + .6 + .1) / 2 = 0.7 ; (.3 + .3) / 2 = 0.3
    torch.testing.assert_close(res.pi[0], torch.tensor([0.7, 0.3], dtype=torch.float64))
    # within-cluster variance: squared distances to (0.25, 0.75): .625, 1.625, .125, 1.125 -> mean 0.875
    # to (10, 1): 1, 1 -> 1
    torch.testing.assert_close(res.cluster_var[0], torch.tensor([0.875, 1.0], dtype=torch.float64))
    assert float(res.u_agent[0]) == pytest.approx(0.7 * 0.875 + 0.3 * 1.0)  # 0.9125
    assert res.counts[0].tolist() == [4.0, 2.0]
    # count shares instead: 4/6, 2/6
    res_c = cluster_candidates(cand, pi, k=2, num_sources=2, share="count")
    torch.testing.assert_close(res_c.pi[0], torch.tensor([4 / 6, 2 / 6], dtype=torch.float64))


def test_variance_is_averaged_over_steps():
    cand, pi = _hand_candidates()
    # add a second step where every candidate sits at the same point: its spread is 0, so the
    # per-step-averaged variance halves: 0.875 / 2, 1 / 2
    cand2 = torch.cat([cand, torch.zeros_like(cand)], dim=2)
    res = cluster_candidates(cand2, pi, k=2, num_sources=2)
    torch.testing.assert_close(res.cluster_var[0], torch.tensor([0.4375, 0.5], dtype=torch.float64))


def test_batched_kmeans_equals_per_agent_and_matches_sklearn_objective():
    from sklearn.cluster import KMeans

    g = torch.Generator().manual_seed(0)
    A, M, T, k = 7, 30, 5, 6
    centres = torch.randn(A, k, 1, 2, generator=g) * 20
    which = torch.randint(0, k, (A, M), generator=g)
    cand = torch.gather(centres.expand(A, k, T, 2), 1, which[:, :, None, None].expand(A, M, T, 2))
    cand = cand + torch.randn(A, M, T, 2, generator=g) * 0.5
    w = torch.rand(A, M, generator=g)
    c_all, a_all, n_all = kmeans_trajectories(cand, w, k)
    for i in range(A):
        c_i, a_i, _ = kmeans_trajectories(cand[i : i + 1], w[i : i + 1], k)
        torch.testing.assert_close(c_i, c_all[i : i + 1])
        assert torch.equal(a_i, a_all[i : i + 1])
        x = cand[i].reshape(M, -1).numpy()
        ours = float(((x - c_all[i].reshape(k, -1).numpy()[a_all[i].numpy()]) ** 2).sum())
        sk = KMeans(k, n_init=10, random_state=0).fit(x).inertia_
        assert ours <= sk * 1.05 + 1e-6  # as good as sklearn's best of 10 restarts on separated blobs
    assert n_all.sum(1).tolist() == [float(M)] * A


def test_fewer_distinct_candidates_than_k_gives_empty_clusters_with_zero_share():
    cand = torch.tensor([[0.0, 0.0], [0.0, 0.0], [5.0, 0.0], [5.0, 0.0]]).view(1, 4, 1, 2)
    res = cluster_candidates(cand, torch.full((1, 4), 0.5), k=3, num_sources=2)
    assert torch.isfinite(res.loc).all() and torch.isfinite(res.u_agent).all()
    assert sorted(res.pi[0].tolist()) == pytest.approx([0.0, 0.5, 0.5])
    assert float(res.u_agent[0]) == 0.0


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = ModelConfig(
        embed_dim=16,
        num_modes=3,
        num_heads=2,
        num_observed=20,
        num_future=10,
        dropout=0.2,
        num_temporal_layers=1,
        num_global_layers=1,
    )
    model = HiVT(cfg).eval()
    scenes = [make_scenario(i, n_agents=4, steps=30, observed=20) for i in range(2)]
    batch = collate([build_features(s, FeatureConfig()) for s in scenes])
    return model, batch


def test_mc_dropout_passes_differ_with_dropout_and_not_without(tiny):
    model, batch = tiny
    outs = mc_dropout_outputs(model, batch, passes=3, seed=1)
    assert not torch.allclose(outs[0].loc, outs[1].loc)
    again = mc_dropout_outputs(model, batch, passes=3, seed=1)
    for a, b in zip(outs, again):  # seeded: reproducible
        torch.testing.assert_close(a.loc, b.loc, rtol=0, atol=0)
    # the model is left in eval mode with dropout off, and the global RNG is untouched
    assert not model.training and not any(m.training for m in model.modules())
    s = torch.get_rng_state()
    mc_dropout_outputs(model, batch, passes=2, seed=5)
    assert torch.equal(s, torch.get_rng_state())
    plain = mc_dropout_outputs(model, batch, passes=3, seed=1, dropout=False)
    with torch.no_grad():
        ref = model(batch)
    for o in plain:
        torch.testing.assert_close(o.loc, ref.loc, rtol=0, atol=0)
    res = mc_dropout_predict(model, batch, passes=4, seed=0)
    assert res.loc.shape == ref.loc.shape and res.pi.shape == ref.pi.shape
    torch.testing.assert_close(res.pi.sum(-1), torch.ones(res.pi.shape[0]))
    assert (res.u_agent > 0).all() and (res.pass_var > 0).all()


def test_ensemble_of_identical_members_reproduces_the_single_model(tiny):
    model, batch = tiny
    members = [model, copy.deepcopy(model), copy.deepcopy(model)]
    with torch.no_grad():
        ref = model(batch)
    res = ensemble_predict(members, batch)
    A, K = ref.pi.shape
    for a in range(A):
        # match every single-model mode to a cluster (a permutation)
        d = ((ref.loc[a][:, None] - res.loc[a][None]) ** 2).sum((-1, -2))  # [K, K]
        perm = d.argmin(1)
        assert sorted(perm.tolist()) == list(range(K))
        torch.testing.assert_close(res.loc[a][perm], ref.loc[a], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(res.pi[a][perm], ref.pi[a], rtol=1e-5, atol=1e-6)
    assert float(res.u_agent.abs().max()) < 1e-6  # identical members: no spread


def test_multi_start_never_worse_than_farthest_point_and_often_better():
    # 5 "members" x 3 modes: two plausible manoeuvres around (0, 0) and (0, 8) per step plus one
    # low-probability junk mode far away, different for every member (farthest-point seeds on junk)
    g = torch.Generator().manual_seed(0)
    A, N, K, T = 60, 5, 3, 4
    t = torch.arange(1, T + 1, dtype=torch.float64)[:, None]
    good = torch.stack([t * torch.tensor([1.0, 0.0]), t * torch.tensor([1.0, 2.0])])  # [2, T, 2]
    cand = torch.empty(A, N, K, T, 2, dtype=torch.float64)
    cand[:, :, :2] = good + 0.3 * torch.randn(A, N, 2, T, 2, generator=g, dtype=torch.float64)
    cand[:, :, 2] = 15 * torch.randn(A, N, 1, 2, generator=g, dtype=torch.float64) * t
    pi = torch.tensor([0.45, 0.45, 0.1], dtype=torch.float64).expand(A, N, K).reshape(A, N * K)
    cand = cand.reshape(A, N * K, T, 2)

    def inertia(centres, assign):
        c = torch.gather(centres, 1, assign[:, :, None, None].expand(-1, -1, T, 2))
        return ((cand - c) ** 2).sum((-1, -2)).sum(1)

    fp = inertia(*kmeans_trajectories(cand, pi, K)[:2])
    multi = inertia(*kmeans_trajectories(cand, pi, K, init_sets=torch.arange(N * K).view(N, K))[:2])
    assert (multi <= fp + 1e-9).all()
    assert (multi < fp - 1e-6).sum() >= 5
