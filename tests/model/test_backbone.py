"""HiVT backbone (model/embedding.py, local_encoder.py, global_interactor.py, hivt.py).

The optimised backbone (dense per-step batching, ELL neighbour lists, factorised attention, fused
embeddings) is checked against a literal edge-list re-implementation of HiVT's message passing
written below with the same parameters, then for invariance, batching, edge cases and size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from model.embedding import MultipleInputEmbedding, SingleInputEmbedding
from model.features import Batch, FeatureConfig, build_features, collate, to_world
from model.hivt import HiVT, ModelConfig, count_parameters
from model.local_encoder import TemporalEncoderLayer
from storage.scenario import Scenario, TrackCategory, VectorMap

torch.set_num_threads(2)


# ------------------------------------------------------------------------------------------------
# synthetic scenes
# ------------------------------------------------------------------------------------------------
def make_scenario(
    rng: np.random.Generator,
    n_agents: int = 6,
    t_obs: int = 6,
    t_fut: int = 5,
    with_map: bool = True,
    drop: float = 0.0,
    spread: float = 35.0,
    sid: str = "scn",
) -> Scenario:
    """Random-walk agents (some far apart so the 50 m radius matters) and a few lanes."""
    T = t_obs + t_fut
    start = rng.uniform(-spread, spread, (n_agents, 2))
    h = rng.uniform(-math.pi, math.pi, n_agents)[:, None] + np.cumsum(rng.normal(0, 0.1, (n_agents, T)), 1)
    vel = rng.uniform(0.5, 10.0, (n_agents, 1, 1)) * np.stack([np.cos(h), np.sin(h)], -1)
    pos = start[:, None] + np.cumsum(vel * 0.1, 1)
    valid = np.ones((n_agents, T), bool)
    if drop:
        valid &= rng.random((n_agents, T)) > drop
    cat = np.full(n_agents, int(TrackCategory.SCORED), np.int8)
    cat[0] = int(TrackCategory.FOCAL)
    valid[0] = True
    vm = None
    if with_map:
        lanes = []
        for i in range(5):
            p0 = rng.uniform(-spread, spread, 2)
            a = rng.uniform(-math.pi, math.pi) + 0.1 * np.arange(8)
            lanes.append(
                np.concatenate([p0[None], p0 + np.cumsum(4.0 * np.stack([np.cos(a), np.sin(a)], -1), 0)])
            )
        vm = VectorMap.from_polylines(
            lanes, is_intersection=[i % 2 == 1 for i in range(5)], lane_type=[0, 0, 1, 2, 4]
        )
    return Scenario(
        scenario_id=sid,
        track_ids=np.array([f"{sid}-{i}" for i in range(n_agents)], dtype=object),
        agent_type=np.zeros(n_agents, np.int8),
        category=cat,
        positions=pos,
        valid=valid,
        num_observed=t_obs,
        sample_rate_hz=10.0,
        headings=h,
        velocities=vel,
        map=vm,
    )


def transform_scenario(scn: Scenario, angle: float, shift: np.ndarray) -> Scenario:
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    vm = scn.map
    if vm is not None:
        vm = VectorMap(
            lane_ids=vm.lane_ids,
            lane_points=vm.lane_points @ R.T + shift,
            lane_offsets=vm.lane_offsets,
            is_intersection=vm.is_intersection,
            lane_type=vm.lane_type,
        )
    return Scenario(
        scenario_id=scn.scenario_id,
        track_ids=scn.track_ids,
        agent_type=scn.agent_type,
        category=scn.category,
        positions=scn.positions @ R.T + shift,
        valid=scn.valid,
        num_observed=scn.num_observed,
        sample_rate_hz=scn.sample_rate_hz,
        headings=scn.headings + angle,
        velocities=scn.velocities @ R.T,
        map=vm,
    )


@dataclass
class StandInOutput:
    loc: Tensor
    pi: Tensor


class StandInDecoder(nn.Module):
    """Tiny decoder with the MultiModalDecoder interface, so the backbone tests do not depend on
    the real heads."""

    def __init__(self, embed_dim: int, future_steps: int, num_modes: int) -> None:
        super().__init__()
        self.T, self.K = future_steps, num_modes
        self.loc = nn.Linear(2 * embed_dim, future_steps * 2)
        self.pi = nn.Linear(2 * embed_dim, 1)

    def forward(self, local_embed: Tensor, global_embed: Tensor) -> StandInOutput:
        K, A, _ = global_embed.shape
        h = torch.cat([local_embed.expand(K, -1, -1), global_embed], dim=-1)
        loc = self.loc(h).view(K, A, self.T, 2).transpose(0, 1)
        return StandInOutput(loc=loc, pi=torch.softmax(self.pi(h).squeeze(-1).t(), dim=-1))


def make_model(t_obs: int, t_fut: int, K: int = 6, seed: int = 0, **kw) -> HiVT:
    torch.manual_seed(seed)
    cfg = ModelConfig(num_observed=t_obs, num_future=t_fut, num_modes=K, **kw)
    model = HiVT(cfg, decoder=StandInDecoder(cfg.embed_dim, t_fut, K))
    # non-trivial LayerNorm affines / biases, so that the folding tricks are really exercised
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.LayerNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.2)
            elif isinstance(m, nn.Linear) and m.bias is not None:
                m.bias.normal_(0, 0.1)
    return model.eval()


# ------------------------------------------------------------------------------------------------
# literal edge-list HiVT (slow, clear) using the optimised model's parameters
# ------------------------------------------------------------------------------------------------
def _rot(v: Tensor, th: Tensor) -> Tensor:
    c, s = torch.cos(th), torch.sin(th)
    return torch.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], -1)


def _scatter_attn(q: Tensor, k: Tensor, v: Tensor, recv: Tensor, R: int) -> Tensor:
    H, d = q.shape[1], q.shape[2]
    s = (q * k).sum(-1) / math.sqrt(d)  # [E, H]
    smax = torch.full((R, H), -math.inf).scatter_reduce(0, recv[:, None].expand(-1, H), s, "amax")
    ex = (s - smax[recv]).exp()
    den = torch.zeros(R, H).index_add(0, recv, ex)
    a = ex / den[recv]
    return torch.zeros(R, H, d).index_add(0, recv, a[..., None] * v).view(R, H * d)


def _gated(blk: nn.Module, x: Tensor, xn: Tensor, m: Tensor) -> Tensor:
    gate = torch.sigmoid(blk.lin_ih(m) + blk.lin_hh(xn))
    x = x + blk.out_proj(m + gate * (blk.lin_self(xn) - m))
    return x + blk.mlp(blk.norm2(x))


def _pairs(
    b: Batch, ok_i: Tensor, ok_j: Tensor, pos: Tensor | None, radius: float | None
) -> tuple[Tensor, Tensor]:
    """(receiver i, sender j) pairs of the same scene, i != j."""
    A = b.num_agents
    i, j = torch.meshgrid(torch.arange(A), torch.arange(A), indexing="ij")
    m = (b.batch[:, None] == b.batch[None, :]) & (i != j) & ok_i[:, None] & ok_j[None, :]
    if radius is not None:
        m &= (pos[None, :] - pos[:, None]).norm(dim=-1) < radius
    return i[m], j[m]


def reference_encode(model: HiVT, b: Batch) -> tuple[Tensor, Tensor]:
    le, gi = model.local_encoder, model.global_interactor
    aa, te, al = le.aa_encoder, le.temporal_encoder, le.al_encoder
    H, D = aa.num_heads, aa.embed_dim
    d = D // H
    A, T = b.num_agents, b.num_observed
    r = model.cfg.local_radius
    th = b.theta
    # (a) agent-agent per step
    steps = []
    for t in range(T):
        z = aa.center_embed(_rot(b.x[:, t], th))
        z = torch.where(b.bos_mask[:, t, None], aa.bos_token[t], z)
        zn = aa.norm1(z)
        i, j = _pairs(b, b.obs_valid[:, t], b.obs_valid[:, t], b.positions[:, t], r)
        e = aa.nbr_embed([_rot(b.x[j, t], th[i]), _rot(b.positions[j, t] - b.positions[i, t], th[i])])
        m = _scatter_attn(
            aa.lin_q(zn[i]).view(-1, H, d), aa.lin_k(e).view(-1, H, d), aa.lin_v(e).view(-1, H, d), i, A
        )
        steps.append(_gated(aa, z, zn, m))
    x = torch.stack(steps, 1)  # [A, T, D]
    # (b) temporal
    x = torch.where(b.obs_valid[..., None], x, te.padding_token)
    x = torch.cat([x, te.cls_token.expand(A, 1, D)], 1) + te.pos_embed
    S = T + 1
    causal = torch.ones(S, S, dtype=torch.bool).tril()
    for layer in te.layers:
        h = layer.norm1(x)
        q, k, v = layer.in_proj(h).view(A, S, 3, H, d).unbind(2)
        s = torch.einsum("aihd,ajhd->ahij", q, k) / math.sqrt(d)
        s = s.masked_fill(~causal, -math.inf).softmax(-1)
        x = x + layer.out_proj(torch.einsum("ahij,ajhd->aihd", s, v).reshape(A, S, D))
        x = x + layer.linear2(torch.relu(layer.linear1(layer.norm2(x))))
    x = te.norm(x[:, -1])
    # (c) agent-lane
    xn = al.norm1(x)
    m = torch.zeros(A, D)
    if b.num_lanes:
        L = b.num_lanes
        ai, li = torch.meshgrid(torch.arange(A), torch.arange(L), indexing="ij")
        p_last = b.positions[:, -1]
        ok = (b.batch[:, None] == b.lane_batch[None, :]) & b.obs_valid[:, -1:]
        if r is not None:
            ok &= (b.lane_positions[None] - p_last[:, None]).norm(dim=-1) < r
        ai, li = ai[ok], li[ok]
        e = al.lane_embed(
            [_rot(b.lane_vectors[li], th[ai]), _rot(b.lane_positions[li] - p_last[ai], th[ai])],
            [
                al.is_intersection_embed[b.lane_is_intersection[li]],
                al.turn_direction_embed[b.lane_turn[li]],
                al.lane_type_embed[b.lane_type[li]],
            ],
        )
        m = _scatter_attn(
            al.lin_q(xn[ai]).view(-1, H, d), al.lin_k(e).view(-1, H, d), al.lin_v(e).view(-1, H, d), ai, A
        )
    local = _gated(al, x, xn, m)
    # global interactor
    i, j = _pairs(b, b.obs_valid[:, -1], b.obs_valid[:, -1], None, None)
    p = b.positions[:, -1]
    dth = th[j] - th[i]
    e = gi.rel_embed([_rot(p[j] - p[i], th[i]), torch.stack([torch.cos(dth), torch.sin(dth)], -1)])
    g = local
    for layer in gi.global_interactor_layers:
        gn = layer.norm1(g)
        q = layer.lin_q_node(gn[i]).view(-1, H, d)
        k = (layer.lin_k_node(gn[j]) + layer.lin_k_edge(e)).view(-1, H, d)
        v = (layer.lin_v_node(gn[j]) + layer.lin_v_edge(e)).view(-1, H, d)
        g = _gated(layer, g, gn, _scatter_attn(q, k, v, i, A))
    g = gi.multihead_proj(gi.norm(g)).view(A, gi.num_modes, D).transpose(0, 1)
    return local, g


# ------------------------------------------------------------------------------------------------
def test_embeddings_fused_path_matches_reference() -> None:
    torch.manual_seed(0)
    emb = MultipleInputEmbedding([2, 2], 64)
    with torch.no_grad():
        for p in emb.parameters():
            p.normal_(0, 0.5)
    a, b, cat = torch.randn(500, 2) * 30, torch.randn(500, 2) * 5, torch.randn(500, 64)
    ref = emb([a, b], [cat])
    torch.testing.assert_close(emb.fused(torch.cat([a, b], 1), categorical=cat), ref, atol=1e-5, rtol=1e-5)
    g, beta = emb.aggr_embed[3].weight, emb.aggr_embed[3].bias
    for grad in (False, True):  # the no-grad path may run other kernels (oneDNN)
        with torch.set_grad_enabled(grad):
            x = torch.cat([a, b], 1)
            torch.testing.assert_close(
                emb.fused(x, categorical=cat, output="normalised") * g + beta, ref, atol=1e-5, rtol=1e-5
            )
            y, rstd = emb.fused(x, categorical=cat, output="centred")
            torch.testing.assert_close(y * rstd[:, None] * g + beta, ref, atol=1e-5, rtol=1e-5)
    assert SingleInputEmbedding(2, 64)(a).shape == (500, 64)


@pytest.mark.parametrize("with_categorical", [False, True])
@pytest.mark.parametrize("use", ["both", "y", "rstd"])
def test_fused_embedding_backward_matches_autograd_of_reference(with_categorical: bool, use: str) -> None:
    """The training path's hand-written backward (model.fused_embedding) gives the gradients that
    autograd gives through HiVT's own formulation, in float64, for either output alone or both."""
    torch.manual_seed(1)
    emb = MultipleInputEmbedding([2, 2], 16).double()
    with torch.no_grad():
        for p in emb.parameters():
            p.add_(0.3 * torch.randn_like(p))
    x = torch.randn(80, 4, dtype=torch.float64) * 4
    cat = torch.randn(80, 16, dtype=torch.float64, requires_grad=True) if with_categorical else None
    leaves = [*emb.parameters(), *([cat] if with_categorical else [])]
    ln = emb.aggr_embed[3]
    ref = emb([x[:, :2], x[:, 2:]], [cat] if with_categorical else None)
    ref_y = (ref - ln.bias) / ln.weight  # y * rstd of the fused path
    y, rstd = emb.fused(x, categorical=cat, output="centred")
    assert y.grad_fn is not None and type(y.grad_fn).__name__ == "FusedEdgeEmbeddingBackward"
    w = torch.randn(80, 16, dtype=torch.float64)
    wr = torch.randn(80, dtype=torch.float64)
    # rstd of the reference: 1 / std of the centred final-LayerNorm input, recomputed independently
    lin = emb.aggr_embed[2]
    h = sum(m(v) for m, v in zip(emb.module_list, (x[:, :2], x[:, 2:]))) + (cat if with_categorical else 0)
    pre = lin(emb.aggr_embed[1](emb.aggr_embed[0](h)))
    ref_rstd = torch.rsqrt(pre.var(dim=1, unbiased=False) + ln.eps)
    def objective(yy, rr, normalised):
        terms = {"y": (normalised * w).sum(), "rstd": (rr * wr).sum()}
        return terms[use] if use != "both" else terms["y"] + terms["rstd"]
    got = torch.autograd.grad(objective(y, rstd, y * rstd[:, None]), leaves, allow_unused=True)
    want = torch.autograd.grad(objective(None, ref_rstd, ref_y), leaves, allow_unused=True)
    for g_got, g_want in zip(got, want):
        if g_got is None and g_want is None:
            continue
        torch.testing.assert_close(_zeros_if_none(g_got, g_want), _zeros_if_none(g_want, g_got), atol=1e-9, rtol=1e-7)


def _zeros_if_none(g, other):
    return torch.zeros_like(other) if g is None else g


@pytest.mark.parametrize("with_map,drop", [(True, 0.0), (True, 0.25), (False, 0.2)])
def test_matches_edge_list_reference(with_map: bool, drop: float) -> None:
    rng = np.random.default_rng(10)
    scenes = [
        make_scenario(rng, n_agents=n, with_map=with_map, drop=drop, spread=45.0, sid=f"s{n}")
        for n in (5, 8, 1, 3)
    ]
    b = collate([build_features(s) for s in scenes])
    model = make_model(6, 5, chunk_edges=37)  # tiny chunks: many chunks, ragged degrees
    with torch.no_grad():
        local, glob = model.encode(b)
        ref_local, ref_glob = reference_encode(model, b)
    torch.testing.assert_close(local, ref_local, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(glob, ref_glob, atol=1e-4, rtol=1e-4)
    # the autograd path (other kernels, no in-place ops) computes the same function
    local_g, glob_g = model.encode(b)
    assert local_g.requires_grad
    torch.testing.assert_close(local_g.detach(), ref_local, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(glob_g.detach(), ref_glob, atol=1e-4, rtol=1e-4)


def test_rotation_translation_invariance() -> None:
    rng = np.random.default_rng(11)
    scn = make_scenario(rng, n_agents=7, drop=0.1)
    model = make_model(6, 5)
    b0 = collate([build_features(scn)])
    with torch.no_grad():
        out0 = model(b0)
        for angle, shift in [(2.3, np.array([4000.0, -2500.0])), (-0.8, np.array([1.5, 7.0]))]:
            b1 = collate([build_features(transform_scenario(scn, angle, shift))])
            out1 = model(b1)
            torch.testing.assert_close(out1.loc, out0.loc, atol=1e-4, rtol=1e-4)
            torch.testing.assert_close(out1.pi, out0.pi, atol=1e-4, rtol=1e-4)
            R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
            w0, w1 = to_world(out0.loc, b0).numpy(), to_world(out1.loc, b1).numpy()
            np.testing.assert_allclose(w1, w0 @ R.T + shift, atol=1e-3)


def test_batching_has_no_cross_scene_leakage() -> None:
    rng = np.random.default_rng(12)
    scenes = [make_scenario(rng, n_agents=n, drop=0.1, sid=f"s{i}") for i, n in enumerate((4, 9, 1, 6))]
    feats = [build_features(s) for s in scenes]
    model = make_model(6, 5, chunk_edges=50)
    with torch.no_grad():
        alone = [model(collate([f])) for f in feats]
        together = model(collate(feats))
        # a scene group split (tiny mask budgets) must not change anything either
        model.local_encoder.aa_encoder.mask_budget = 1
        model.local_encoder.al_encoder.mask_budget = 1
        model.global_interactor.pair_budget = 1
        split = model(collate(feats))
    o = 0
    for f, a in zip(feats, alone):
        n = f.num_agents
        torch.testing.assert_close(together.loc[o : o + n], a.loc, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(together.pi[o : o + n], a.pi, atol=1e-5, rtol=1e-5)
        o += n
    torch.testing.assert_close(split.loc, together.loc, atol=1e-5, rtol=1e-5)


def test_eth_horizon_no_map_edge_cases_and_real_decoder() -> None:
    rng = np.random.default_rng(13)
    a = make_scenario(rng, n_agents=1, t_obs=8, t_fut=12, with_map=False, sid="one")
    c = make_scenario(rng, n_agents=4, t_obs=8, t_fut=12, with_map=False, drop=0.3, sid="partial")
    c.valid[2, :7] = False  # single valid observed step
    c.valid[2, 7] = True
    feats = [build_features(a, FeatureConfig()), build_features(c)]
    assert feats[1].obs_valid[2].sum() == 1
    b = collate(feats)
    from model.decoder import HEADS, MultiModalDecoder

    for head in HEADS:
        torch.manual_seed(0)
        model = HiVT(ModelConfig(num_observed=8, num_future=12, num_modes=20, head=head)).eval()
        assert isinstance(model.decoder, MultiModalDecoder)
        with torch.no_grad():
            out = model(b)
        assert out.loc.shape == (b.num_agents, 20, 12, 2) and out.pi.shape == (b.num_agents, 20)
        assert torch.isfinite(out.loc).all() and torch.allclose(out.pi.sum(-1), torch.ones(b.num_agents))
    local, glob = model.encode(b)
    assert local.shape == (b.num_agents, 64) and glob.shape == (20, b.num_agents, 64)


def test_training_step_gradients_finite() -> None:
    rng = np.random.default_rng(14)
    b = collate([build_features(make_scenario(rng, n_agents=n, drop=0.3, sid=f"s{n}")) for n in (1, 5)])
    model = make_model(6, 5).train()
    out = model(b)
    loss = ((out.loc - b.y[:, None]) ** 2).sum(-1)[b.y_valid[:, None].expand(-1, 6, -1)].mean()
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert len(grads) > 0.9 * len(list(model.parameters()))
    assert all(torch.isfinite(g).all() for g in grads)


def test_dropout_modes() -> None:
    rng = np.random.default_rng(15)
    b = collate([build_features(make_scenario(rng, n_agents=5))])
    model = make_model(6, 5, dropout=0.3)
    with torch.no_grad():
        e1, e2 = model(b).loc, model(b).loc
        assert torch.equal(e1, e2)  # eval: deterministic
        model.enable_mc_dropout(True)
        assert not model.training
        m1, m2 = model(b).loc, model(b).loc
        assert not torch.allclose(m1, m2)  # MC dropout: stochastic
        model.enable_mc_dropout(False)
        assert torch.equal(model(b).loc, e1)


def test_fast_dropout_statistics() -> None:
    from model.embedding import Dropout

    torch.manual_seed(0)
    d = Dropout(0.1)
    y = d(torch.ones(200_000))
    kept = y > 0
    assert abs(kept.float().mean().item() - 0.9) < 0.005
    torch.testing.assert_close(y[kept], torch.full_like(y[kept], 1 / 0.9))
    x = torch.randn(7, 5, requires_grad=True)
    d(x).sum().backward()
    g = x.grad.flatten()
    assert torch.all((g == 0) | torch.isclose(g, torch.tensor(1 / 0.9)))
    assert torch.equal(d.eval()(x), x)


def test_temporal_layer_is_causal() -> None:
    torch.manual_seed(0)
    layer = TemporalEncoderLayer(64, 8, 0.0).eval()
    x = torch.randn(3, 11, 64)
    y = x.clone()
    y[:, 6:] += torch.randn(3, 5, 64)
    with torch.no_grad():
        ox, oy = layer(x), layer(y)
        torch.testing.assert_close(ox[:, :6], oy[:, :6])
        assert not torch.allclose(ox[:, 6:], oy[:, 6:])
        torch.testing.assert_close(layer(x, last_only=True), ox[:, -1], atol=1e-5, rtol=1e-5)


def test_parameter_count_close_to_hivt64() -> None:
    from model.decoder import HEADS

    for t_obs, t_fut in [(20, 30), (50, 60)]:
        for head in HEADS:
            model = HiVT(ModelConfig(num_observed=t_obs, num_future=t_fut, num_modes=6, head=head))
            counts = model.num_parameters()
            print(f"{t_obs}+{t_fut} {head}: {counts}")
            assert counts["total"] == count_parameters(model)
            assert abs(counts["total"] - 662_000) / 662_000 < 0.10
    # the backbone alone: identical to HiVT-64's at AV1 horizons up to the lane-type embedding
    assert (
        count_parameters(HiVT(ModelConfig(num_observed=20, num_future=30), decoder=nn.Identity())) == 616_064
    )


def test_config_roundtrip() -> None:
    cfg = ModelConfig(num_observed=8, num_future=12, num_modes=20, head="laplace")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        ModelConfig.from_dict({"embed_dims": 3})
    model = make_model(6, 5)
    with pytest.raises(ValueError, match="observed"):
        rng = np.random.default_rng(0)
        model(collate([build_features(make_scenario(rng, t_obs=8))]))
