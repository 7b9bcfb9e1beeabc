"""Uncertainty aggregation (REFERENCE 1.3) on hand-worked examples."""

from __future__ import annotations

import math

import pytest
import torch

from model.decoder import DecoderOutput, MultiModalDecoder
from model.uncertainty import compute_uncertainty, nig_uncertainty, normalized_entropy




def d(x):
    return torch.tensor(x, dtype=torch.float64)


def _hand_evidential() -> DecoderOutput:
    """One agent, K = 2 modes, T = 2 steps; x and y axes get identical parameters.

    mode 0, both steps: nu = 1, alpha = 2, beta = 1
        aleatoric = 1/(2-1) = 1, epistemic = 1/((2-1)*1) = 1 per axis -> U_point = 2*(1+1) = 4
        U_traj,0 = (4 + 4)/2 = 4
    mode 1, step 0: nu = 2, alpha = 3, beta = 4
        aleatoric = 4/2 = 2, epistemic = 4/(2*2) = 1 per axis -> U_point = 2*(2+1) = 6
    mode 1, step 1: nu = 2, alpha = 3, beta = 2
        aleatoric = 2/2 = 1, epistemic = 2/(2*2) = 0.5 per axis -> U_point = 2*(1+0.5) = 3
        U_traj,1 = (6 + 3)/2 = 4.5
    Dirichlet: evidence = [3, 1] -> alpha = [4, 2], S = 6, p = [2/3, 1/3], U_cls = K/S = 2/6 = 1/3
    u_agent_prob = 2/3*4 + 1/3*4.5 = 8/3 + 1.5 = 4.1666...
    u_agent      = (1/2) * (1/3*4 + 1/3*4.5) = 8.5/6 = 1.41666...
    u_top        = U_cls * U_traj of the top mode (p_0 = 2/3) = 1/3 * 4 = 1.3333...
    aleatoric_mean = mean(2, 2, 4, 2) = 2.5; epistemic_mean = mean(2, 2, 2, 1) = 1.75
    """
    nu = d([[[[1, 1], [1, 1]], [[2, 2], [2, 2]]]])
    alpha = d([[[[2, 2], [2, 2]], [[3, 3], [3, 3]]]])
    beta = d([[[[1, 1], [1, 1]], [[4, 4], [2, 2]]]])
    ev = d([[3.0, 1.0]])
    da = ev + 1
    return DecoderOutput(
        loc=torch.zeros(1, 2, 2, 2, dtype=torch.float64), pi=da / da.sum(-1, keepdim=True),
        mode_logits=d([[0.0, 0.0]]), nu=nu, alpha=alpha, beta=beta, evidence=ev, dirichlet_alpha=da,
    )


def test_hand_worked_evidential_aggregation():
    u = compute_uncertainty(_hand_evidential())
    torch.testing.assert_close(u.u_point, d([[[4.0, 4.0], [6.0, 3.0]]]))
    torch.testing.assert_close(u.u_traj, d([[4.0, 4.5]]))
    assert float(u.u_cls[0]) == pytest.approx(1 / 3)
    assert float(u.u_agent_prob[0]) == pytest.approx(8 / 3 + 1.5)
    assert float(u.u_agent[0]) == pytest.approx(8.5 / 6)
    assert float(u.u_top[0]) == pytest.approx(4 / 3)
    assert float(u.aleatoric_mean[0]) == pytest.approx(2.5)
    assert float(u.epistemic_mean[0]) == pytest.approx(1.75)
    # identity documented in model/uncertainty.py
    assert float(u.u_agent[0]) == pytest.approx(float(u.u_cls[0] * (u.aleatoric_mean[0] + u.epistemic_mean[0])))
    assert u.aleatoric.shape == u.epistemic.shape == (1, 2, 2, 2)


def test_hand_worked_laplace_aggregation():
    # b = 1 everywhere for mode 0, b = 2 for mode 1: aleatoric = 2 b^2 = 2 / 8 per axis, epistemic 0
    # U_point = 4 / 16 -> U_traj = [4, 16]; equal logits -> p = [.5, .5], U_cls = H/log2 = 1
    # u_agent_prob = .5*4 + .5*16 = 10; u_agent = (1/2)*(1*4 + 1*16) = 10
    scale = torch.ones(1, 2, 2, 2, dtype=torch.float64)
    scale[:, 1] = 2.0
    logits = d([[0.3, 0.3]])
    out = DecoderOutput(loc=torch.zeros_like(scale), pi=torch.softmax(logits, -1), mode_logits=logits, scale=scale)
    u = compute_uncertainty(out)
    torch.testing.assert_close(u.u_traj, d([[4.0, 16.0]]))
    assert float(u.u_cls[0]) == pytest.approx(1.0)
    assert float(u.u_agent_prob[0]) == pytest.approx(10.0)
    assert float(u.u_agent[0]) == pytest.approx(10.0)
    assert float(u.epistemic_mean[0]) == 0.0


def test_evidential_reg_uses_normalized_entropy():
    # p = [0.9, 0.1]: H = -(0.9 ln 0.9 + 0.1 ln 0.1) = 0.325083; / ln 2 = 0.468996
    out = _hand_evidential()
    p = d([[0.9, 0.1]])
    out = DecoderOutput(loc=out.loc, pi=p, mode_logits=torch.log(p), nu=out.nu, alpha=out.alpha, beta=out.beta)
    u = compute_uncertainty(out)
    h = -(0.9 * math.log(0.9) + 0.1 * math.log(0.1)) / math.log(2)
    assert float(u.u_cls[0]) == pytest.approx(h)
    assert float(u.u_agent[0]) == pytest.approx(h * (4 + 4.5) / 2)
    assert float(u.u_agent_prob[0]) == pytest.approx(0.9 * 4 + 0.1 * 4.5)


def test_normalized_entropy_edges():
    torch.testing.assert_close(normalized_entropy(d([[1.0, 0.0, 0.0], [1 / 3, 1 / 3, 1 / 3]])), d([0.0, 1.0]))


def test_nig_uncertainty_monotone_in_evidence():
    ale, epi = nig_uncertainty(d([0.5, 5.0]), d([3.0, 3.0]), d([1.0, 1.0]))
    torch.testing.assert_close(ale, d([0.5, 0.5]))
    torch.testing.assert_close(epi, d([1.0, 0.1]))  # more nu -> less epistemic, same aleatoric


@pytest.mark.parametrize("head", ["laplace", "evidential-reg", "evidential"])
def test_decoder_output_aggregates_finite(head):
    torch.manual_seed(0)
    dec = MultiModalDecoder(head, 16, 5, 3)
    for s in (1e-3, 1.0, 1e3):
        out = dec(torch.randn(4, 16) * s, torch.randn(3, 4, 16) * s)
        u = compute_uncertainty(out)
        for name in ("u_point", "u_traj", "u_cls", "u_agent_prob", "u_agent", "u_top", "aleatoric_mean",
                     "epistemic_mean"):
            v = getattr(u, name)
            assert torch.isfinite(v).all() and (v >= 0).all(), (head, s, name)
        assert u.u_agent.shape == (4,) and u.u_traj.shape == (4, 3) and u.u_point.shape == (4, 3, 5)
        assert (u.u_cls <= 1 + 1e-6).all()
