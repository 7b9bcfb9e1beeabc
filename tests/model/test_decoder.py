"""MultiModalDecoder: shapes, constraints, numerical safety, parameter budget, and a learning check."""

from __future__ import annotations

import pytest
import torch

from model.decoder import HEADS, MultiModalDecoder
from model.losses import TrajectoryLoss, mode_l2

A, D, K, T = 7, 32, 6, 12




def _inputs(scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(A, D, generator=g) * scale, torch.randn(K, A, D, generator=g) * scale


@pytest.mark.parametrize("head", HEADS)
def test_shapes_and_constraints(head):
    torch.manual_seed(0)
    dec = MultiModalDecoder(head, D, T, K)
    out = dec(*_inputs())
    assert out.head == head
    assert out.loc.shape == (A, K, T, 2)
    assert out.pi.shape == out.mode_logits.shape == (A, K)
    torch.testing.assert_close(out.pi.sum(-1), torch.ones(A))
    assert (out.pi > 0).all()
    if head == "laplace":
        assert out.scale.shape == (A, K, T, 2) and (out.scale >= 1e-3).all()
        assert out.nu is None and out.alpha is None and out.beta is None and out.evidence is None
        torch.testing.assert_close(out.pi, torch.softmax(out.mode_logits, -1))
    else:
        assert out.scale is None
        for p in (out.nu, out.alpha, out.beta):
            assert p.shape == (A, K, T, 2)
        assert (out.nu > 0).all() and (out.alpha > 1).all() and (out.beta > 0).all()
        assert out.gamma is out.loc
    if head == "evidential":
        assert out.evidence.shape == out.dirichlet_alpha.shape == (A, K)
        assert (out.evidence >= 0).all()
        torch.testing.assert_close(out.dirichlet_alpha, out.evidence + 1)
        torch.testing.assert_close(out.pi, out.dirichlet_alpha / out.dirichlet_alpha.sum(-1, keepdim=True))
        torch.testing.assert_close(out.evidence, torch.nn.functional.softplus(out.mode_logits))
    elif head == "evidential-reg":
        assert out.evidence is None and out.dirichlet_alpha is None
        torch.testing.assert_close(out.pi, torch.softmax(out.mode_logits, -1))


def test_mode_k_depends_on_global_k():
    # loc for mode k must come from global_embed[k]: permuting modes permutes outputs
    torch.manual_seed(0)
    dec = MultiModalDecoder("evidential", D, T, K)
    local, glob = _inputs()
    perm = torch.randperm(K)
    a, b = dec(local, glob), dec(local, glob[perm])
    torch.testing.assert_close(b.loc, a.loc[:, perm])
    torch.testing.assert_close(b.mode_logits, a.mode_logits[:, perm])
    torch.testing.assert_close(b.nu, a.nu[:, perm])


def test_bad_arguments():
    with pytest.raises(ValueError):
        MultiModalDecoder("gaussian", D, T, K)
    dec = MultiModalDecoder("laplace", D, T, K)
    with pytest.raises(ValueError):
        dec(torch.randn(A, D), torch.randn(K - 1, A, D))


@pytest.mark.parametrize("head", HEADS)
@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3, 0.0])
def test_extreme_inputs_finite_values_and_gradients(head, scale):
    torch.manual_seed(0)
    dec = MultiModalDecoder(head, D, T, K)
    out = dec(*_inputs(scale))
    for name in ("loc", "pi", "mode_logits", "scale", "nu", "alpha", "beta", "evidence", "dirichlet_alpha"):
        v = getattr(out, name)
        if v is not None:
            assert torch.isfinite(v).all(), (head, scale, name)
    y = torch.randn(A, T, 2) * 10
    valid = torch.ones(A, T, dtype=torch.bool)
    loss = TrajectoryLoss(head)(out, y, valid, epoch=5)["loss"]
    assert torch.isfinite(loss)
    loss.backward()
    for n, p in dec.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), (head, scale, n)


def test_extreme_mode_logits_evidence_clamped():
    dec = MultiModalDecoder("evidential", D, T, K)
    with torch.no_grad():
        dec.pi[-1].bias.fill_(1e30)
    out = dec(*_inputs())
    assert torch.isfinite(out.evidence).all() and (out.evidence <= dec.max_evidence).all()
    assert torch.isfinite(out.pi).all()


def test_parameter_count_vs_hivt():
    # HiVT MLPDecoder, D = 64, T = 30 (K does not enter: modes share the MLPs):
    #   aggr_embed: Linear(128, 64) 128*64+64 = 8256, LayerNorm(64) 128           ->  8384
    #   loc:   Linear(64, 64) 4160, LN 128, Linear(64, 60) 64*60+60 = 3900        ->  8188
    #   scale: same as loc                                                         ->  8188
    #   pi: Linear(128, 64) 8256, LN 128, Linear(64, 64) 4160, LN 128, Linear(64, 1) 65 -> 12737
    #   total 8384 + 8188 + 8188 + 12737 = 37497
    hivt = 8384 + 8188 + 8188 + 12737
    assert hivt == 37497
    assert MultiModalDecoder("laplace", 64, 30, 6).num_parameters() == hivt
    # NIG branch replaces scale: last layer Linear(64, 180) = 64*180 + 180 = 11700 instead of 3900,
    # i.e. +7800 = (T*2*2)*(D+1); the Dirichlet head reuses the pi MLP (no extra parameters).
    for head in ("evidential-reg", "evidential"):
        assert MultiModalDecoder(head, 64, 30, 6).num_parameters() == hivt + 7800
    # Argoverse 2 horizon T = 60: +15600 (~16K; the paper reports 678K vs HiVT's 662K).
    extra60 = MultiModalDecoder("evidential", 64, 60, 6).num_parameters() - MultiModalDecoder("laplace", 64, 60, 6).num_parameters()
    assert extra60 == 4 * 60 * 65 == 15600
    assert MultiModalDecoder("evidential", 64, 30, 6).num_parameters() == MultiModalDecoder("evidential", 64, 30, 20).num_parameters()


@pytest.mark.parametrize("head", HEADS)
def test_learns_fixed_target(head):
    """Fixed random embeddings, fixed target: 200 Adam steps must cut the best-mode ADE by >= 90%
    and lower the loss by > 2 nats, with every step finite."""
    torch.manual_seed(0)
    a, d, k, t = 4, 32, 2, 6
    local, glob = torch.randn(a, d), torch.randn(k, a, d)
    y = torch.cumsum(torch.randn(a, t, 2), dim=1)
    valid = torch.ones(a, t, dtype=torch.bool)
    valid[0, t // 2:] = False
    dec = MultiModalDecoder(head, d, t, k)
    crit = TrajectoryLoss(head)
    opt = torch.optim.Adam(dec.parameters(), lr=1e-2)

    def ade(out):
        return float((mode_l2(out.loc.detach(), y, valid).min(-1).values / valid.sum(-1)).mean())

    for step in range(200):
        out = dec(local, glob)
        res = crit(out, y, valid, epoch=step // 20)
        assert torch.isfinite(res["loss"]), step
        if step == 0:
            loss0, ade0 = float(res["loss"].detach()), ade(out)
        opt.zero_grad()
        res["loss"].backward()
        opt.step()
    with torch.no_grad():
        out = dec(local, glob)
        res = crit(out, y, valid, epoch=10)
    assert ade(out) <= 0.1 * ade0, (ade0, ade(out))
    assert float(res["loss"]) < loss0 - 2.0, (loss0, float(res["loss"]))
    assert float(res["nll"]) < 0.0
