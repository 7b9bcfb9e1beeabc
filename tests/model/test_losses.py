"""Loss functions checked against scipy / torch.distributions / hand computations (REFERENCE 1-2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy import stats
from scipy.special import logsumexp

from model.decoder import DecoderOutput
from model.losses import (
    LossConfig,
    TrajectoryLoss,
    annealing_coefficient,
    best_mode,
    dirichlet_kl_uniform,
    dirichlet_sse_loss,
    laplace_nll,
    misleading_evidence_kl,
    mode_l2,
    nig_evidence_reg,
    nig_kl,
    nig_kl_to_prior,
    nig_nll,
    soft_mode_target,
    soft_target_cross_entropy,
)




def t64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


# ----------------------------------------------------------------------------- NIG

def test_nig_nll_matches_student_t():
    rng = np.random.default_rng(0)
    n = 500
    y = rng.normal(0, 3, n)
    gamma = rng.normal(0, 2, n)
    nu = np.exp(rng.uniform(-4, 3, n))
    alpha = 1.0 + np.exp(rng.uniform(-4, 3, n))
    beta = np.exp(rng.uniform(-4, 3, n))
    expected = -stats.t.logpdf(y, df=2 * alpha, loc=gamma, scale=np.sqrt(beta * (1 + nu) / (nu * alpha)))
    got = nig_nll(t64(y), t64(gamma), t64(nu), t64(alpha), t64(beta)).numpy()
    np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-10)


def test_nig_nll_float32_extremes_finite():
    y = torch.tensor([0.0, 1e3, -1e3, 1e-6, 50.0])
    gamma = torch.zeros(5)
    nu = torch.tensor([1e-6, 1e-6, 1e6, 1.0, 1e4])
    alpha = torch.tensor([1.0 + 1e-6, 1e4, 1.0 + 1e-6, 1e6, 2.0])
    beta = torch.tensor([1e-6, 1e-6, 1e6, 1e-6, 1e4])
    for p in (nu, alpha, beta):
        p.requires_grad_(True)
    nll = nig_nll(y, gamma, nu, alpha, beta)
    assert torch.isfinite(nll).all()
    nll.sum().backward()
    for p in (nu, alpha, beta):
        assert torch.isfinite(p.grad).all()


def test_nig_evidence_reg():
    # |1.5 - 0.5| * (2*2 + 3) = 7;  |-1 - 1| * (2*0.5 + 1.5) = 5
    got = nig_evidence_reg(t64([1.5, -1.0]), t64([0.5, 1.0]), t64([2.0, 0.5]), t64([3.0, 1.5]))
    np.testing.assert_allclose(got.numpy(), [7.0, 5.0])


def _mc_nig_kl(g1, n1, a1, b1, g2, n2, a2, b2, n=200_000, seed=0):
    """Monte-Carlo KL(NIG1 || NIG2): sigma^2 ~ InvGamma(a1, b1), mu ~ N(g1, sigma^2 / n1)."""
    rng = np.random.default_rng(seed)
    s2 = stats.invgamma.rvs(a1, scale=b1, size=n, random_state=rng)
    mu = rng.normal(g1, np.sqrt(s2 / n1))
    lp1 = stats.norm.logpdf(mu, g1, np.sqrt(s2 / n1)) + stats.invgamma.logpdf(s2, a1, scale=b1)
    lp2 = stats.norm.logpdf(mu, g2, np.sqrt(s2 / n2)) + stats.invgamma.logpdf(s2, a2, scale=b2)
    return float(np.mean(lp1 - lp2))


def _repo_nig_kl(g1, n1, a1, b1, g2, n2, a2, b2):
    """The aamini/evidential-deep-learning form: (a1 - 1) / b1 in the first term (wrong)."""
    t = [t64(v) for v in (g1, n1, a1, b1, g2, n2, a2, b2)]
    return float(nig_kl(*t)) - 0.5 * (1.0 / b1) * n2 * (g2 - g1) ** 2


KL_CASES = [
    # REFERENCE's own check case is not given with its parameters; this one has closed form 0.7104
    # and repo form 0.5604, close to the 0.7105 / 0.561 quoted there.
    (0.0, 0.5, 1.5, 5.0, 1.0, 1.5, 1.5, 4.0),
    (0.3, 2.0, 3.0, 1.5, -0.5, 1.0, 2.0, 2.5),
    (1.0, 0.8, 2.5, 0.7, 0.0, 0.3, 1.2, 1.0),
    # Same InvGamma and nu: only the mean term is left, 0.5 * (a1/b1) * n2 * (g2-g1)^2 = 0.5*2*1*4 = 4.
    (0.0, 1.0, 4.0, 2.0, 2.0, 1.0, 4.0, 2.0),
]


@pytest.mark.parametrize("params", KL_CASES)
def test_nig_kl_matches_monte_carlo_and_repo_form_fails(params):
    closed = float(nig_kl(*[t64(v) for v in params]))
    mc = _mc_nig_kl(*params)
    assert abs(closed - mc) / mc < 0.015, (closed, mc)
    repo = _repo_nig_kl(*params)
    assert abs(repo - mc) / mc > 0.10, (repo, mc)


def test_nig_kl_hand_case_and_identity():
    assert float(nig_kl(*[t64(v) for v in KL_CASES[3]])) == pytest.approx(4.0, abs=1e-12)
    assert float(nig_kl(*[t64(v) for v in KL_CASES[0]])) == pytest.approx(0.7104, abs=5e-5)
    same = [t64(v) for v in (0.7, 1.3, 2.2, 0.9)]
    assert float(nig_kl(*same, *same)) == pytest.approx(0.0, abs=1e-12)


def test_nig_kl_to_prior():
    # At the prior itself (nu = omega, alpha = 1 + omega) the KL is zero; more evidence costs more.
    omega = 0.01
    g, b = t64([0.4, 0.4, 0.4]), t64([2.0, 2.0, 2.0])
    nu = t64([omega, 1.0, 10.0])
    alpha = t64([1 + omega, 3.0, 30.0])
    kl = nig_kl_to_prior(g, nu, alpha, b, omega)
    assert float(kl[0]) == pytest.approx(0.0, abs=1e-12)
    assert 0 < float(kl[1]) < float(kl[2])
    # equals the general KL with m0 = NIG(gamma, omega, 1 + omega, beta)
    ref = nig_kl(g, nu, alpha, b, g, torch.full_like(nu, omega), torch.full_like(nu, 1 + omega), b)
    torch.testing.assert_close(kl, ref)


# ----------------------------------------------------------------------------- Laplace / CE

def test_laplace_nll_matches_scipy():
    rng = np.random.default_rng(1)
    y, mu = rng.normal(0, 3, 200), rng.normal(0, 3, 200)
    b = np.exp(rng.uniform(-2, 3, 200))  # scipy's logpdf underflows to -inf for |y-mu|/b > ~745
    np.testing.assert_allclose(
        laplace_nll(t64(y), t64(mu), t64(b)).numpy(), -stats.laplace.logpdf(y, loc=mu, scale=b), rtol=1e-12
    )


def test_soft_target_cross_entropy_manual():
    logits = np.array([[1.0, 2.0, 3.0], [0.0, -1.0, 5.0]])
    target = np.array([[0.2, 0.3, 0.5], [1.0, 0.0, 0.0]])
    log_p = logits - logsumexp(logits, axis=1, keepdims=True)
    expected = -(target * log_p).sum(axis=1)
    # row 2 by hand: -log softmax([0,-1,5])_0 = log(1 + e^-1 + e^5) = 5.0071...
    assert expected[1] == pytest.approx(math.log(1 + math.exp(-1) + math.exp(5)))
    np.testing.assert_allclose(soft_target_cross_entropy(t64(logits), t64(target)).numpy(), expected)


# ----------------------------------------------------------------------------- Dirichlet

def test_dirichlet_sse_hand_computation():
    # alpha = [3, 1, 1]: S = 5, p = [0.6, 0.2, 0.2], y = [1, 0, 0]
    # squared error: 0.4^2 + 0.2^2 + 0.2^2 = 0.24
    # variance: (0.6*0.4 + 0.2*0.8 + 0.2*0.8) / (5 + 1) = 0.56 / 6 = 0.093333...
    # total: 0.333333...
    got = dirichlet_sse_loss(t64([[1.0, 0.0, 0.0]]), t64([[3.0, 1.0, 1.0]]))
    assert float(got[0]) == pytest.approx(0.24 + 0.56 / 6, rel=1e-12)
    # soft target [0.5, 0.5, 0]: (0.1^2 + 0.3^2 + 0.2^2) + 0.56/6 = 0.14 + 0.093333
    got = dirichlet_sse_loss(t64([0.5, 0.5, 0.0]), t64([3.0, 1.0, 1.0]))
    assert float(got) == pytest.approx(0.14 + 0.56 / 6, rel=1e-12)


def test_dirichlet_kl_uniform_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    alpha = 1.0 + torch.rand(50, 6, generator=g, dtype=torch.float64) * torch.tensor([0.01, 0.1, 1, 10, 100, 1000.0], dtype=torch.float64)
    ref = torch.distributions.kl_divergence(
        torch.distributions.Dirichlet(alpha), torch.distributions.Dirichlet(torch.ones_like(alpha))
    )
    torch.testing.assert_close(dirichlet_kl_uniform(alpha), ref)
    assert float(dirichlet_kl_uniform(torch.ones(1, 6, dtype=torch.float64))[0]) == pytest.approx(0.0, abs=1e-12)


def test_misleading_evidence_kl():
    y = t64([1.0, 0.0, 0.0])
    # all evidence on the target mode is not misleading: alpha~ = [1, 1, 1] -> KL 0
    assert float(misleading_evidence_kl(y, t64([50.0, 1.0, 1.0]))) == pytest.approx(0.0, abs=1e-12)
    # evidence on mode 1: alpha~ = [1, 2, 1]
    ref = torch.distributions.kl_divergence(
        torch.distributions.Dirichlet(t64([1.0, 2.0, 1.0])), torch.distributions.Dirichlet(t64([1.0, 1.0, 1.0]))
    )
    assert float(misleading_evidence_kl(y, t64([3.0, 2.0, 1.0]))) == pytest.approx(float(ref), rel=1e-10)


def test_annealing_coefficient():
    assert [annealing_coefficient(e, 10) for e in (0, 5, 10, 30)] == [0.0, 0.5, 1.0, 1.0]
    assert annealing_coefficient(3, 0) == 1.0


# ----------------------------------------------------------------------------- best mode

def _hand_modes():
    # A = 2, K = 3, T = 2
    y = t64([[[1, 0], [2, 0]], [[0, 0], [0, 0]]])
    loc = t64(
        [
            # agent 0 (step 1 invalid): L2 per mode over step 0 only = [1, 0.5, 0]
            [[[0, 0], [0, 0]], [[1, 0.5], [2, 1]], [[1, 0], [5, 0]]],
            # agent 1 (all valid): mode0 5+0, mode1 1+1, mode2 0+3 -> [5, 2, 3]
            [[[3, 4], [0, 0]], [[1, 0], [1, 0]], [[0, 0], [0, 3]]],
        ]
    )
    valid = torch.tensor([[True, False], [True, True]])
    return loc, y, valid


def test_best_mode_hand_example():
    loc, y, valid = _hand_modes()
    torch.testing.assert_close(mode_l2(loc, y, valid), t64([[1.0, 0.5, 0.0], [5.0, 2.0, 3.0]]))
    # Without the mask agent 0 would pick mode 1 (1.5 vs 3 for mode 2).
    assert best_mode(loc, y, valid).tolist() == [2, 1]
    assert best_mode(loc, y, torch.ones_like(valid)).tolist() == [1, 1]
    soft = soft_mode_target(loc, y, valid)
    # agent 0: softmax(-[1, .5, 0] / 1); agent 1: softmax(-[5, 2, 3] / 2)
    torch.testing.assert_close(soft[0], torch.softmax(t64([-1.0, -0.5, 0.0]), 0))
    torch.testing.assert_close(soft[1], torch.softmax(t64([-2.5, -1.0, -1.5]), 0))
    assert not soft.requires_grad


# ----------------------------------------------------------------------------- TrajectoryLoss

def _random_output(head: str, A=5, K=3, T=4, seed=0, dtype=torch.float64) -> DecoderOutput:
    g = torch.Generator().manual_seed(seed)

    def r(*s):
        return torch.randn(*s, generator=g, dtype=dtype)

    loc = r(A, K, T, 2)
    logits = r(A, K)
    if head == "laplace":
        return DecoderOutput(loc=loc, pi=torch.softmax(logits, -1), mode_logits=logits, scale=F.softplus(r(A, K, T, 2)) + 0.1)
    nu, alpha, beta = F.softplus(r(A, K, T, 2)) + 0.1, F.softplus(r(A, K, T, 2)) + 1.1, F.softplus(r(A, K, T, 2)) + 0.1
    if head == "evidential-reg":
        return DecoderOutput(loc=loc, pi=torch.softmax(logits, -1), mode_logits=logits, nu=nu, alpha=alpha, beta=beta)
    ev = F.softplus(logits)
    da = ev + 1
    return DecoderOutput(loc=loc, pi=da / da.sum(-1, keepdim=True), mode_logits=logits, nu=nu, alpha=alpha, beta=beta,
                         evidence=ev, dirichlet_alpha=da)


def _target(A=5, T=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(A, T, 2, generator=g, dtype=torch.float64)
    valid = torch.rand(A, T, generator=g) > 0.3
    valid[0] = True
    return y, valid


def test_laplace_loss_equals_hivt_manual():
    out = _random_output("laplace")
    y, valid = _target()
    res = TrajectoryLoss("laplace")(out, y, valid, epoch=0)
    # manual HiVT: best mode by summed L2, Laplace NLL mean over valid (step, coord) elements,
    # soft-target CE mean over agents with a valid step.
    A = y.shape[0]
    l2 = (torch.linalg.vector_norm(out.loc - y[:, None], dim=-1) * valid[:, None]).sum(-1)
    best = l2.argmin(-1)
    mu, b = out.loc[torch.arange(A), best], out.scale[torch.arange(A), best]
    el = torch.log(2 * b) + (y - mu).abs() / b
    m = valid[..., None].expand_as(el)
    nll = el[m].mean()
    has = valid.any(-1)
    soft = torch.softmax(-l2 / valid.sum(-1, keepdim=True).clamp(min=1), -1)
    ce = (-(soft * torch.log_softmax(out.mode_logits, -1)).sum(-1))[has].mean()
    torch.testing.assert_close(res["nll"], nll)
    torch.testing.assert_close(res["cls"], ce)
    torch.testing.assert_close(res["loss"], nll + ce)


def test_evidential_reg_loss_components():
    out = _random_output("evidential-reg")
    y, valid = _target()
    cfg = LossConfig(lambda1=0.2, lambda2=0.5)
    res = TrajectoryLoss("evidential-reg", cfg)(out, y, valid)
    A = y.shape[0]
    best = best_mode(out.loc, y, valid)
    ix = torch.arange(A)
    g, n, a, b = out.loc[ix, best], out.nu[ix, best], out.alpha[ix, best], out.beta[ix, best]
    m = valid[..., None].expand_as(g)
    nll = nig_nll(y, g, n, a, b)[m].mean()
    evreg = nig_evidence_reg(y, g, n, a)[m].mean()
    kl = ((y - g).abs() * nig_kl_to_prior(g, n, a, b, 0.01))[m].mean()
    torch.testing.assert_close(res["nll"], nll)
    torch.testing.assert_close(res["evreg"], evreg)
    torch.testing.assert_close(res["kl"], kl)
    torch.testing.assert_close(res["loss"], nll + 0.2 * evreg + 0.5 * kl + res["ce"])


def test_evidential_loss_annealing_and_targets():
    out = _random_output("evidential")
    y, valid = _target()
    crit = TrajectoryLoss("evidential", LossConfig(lambda3=1.0, anneal_epochs=10))
    r0, r5, r20 = (crit(out, y, valid, epoch=e) for e in (0, 5, 20))
    assert float(r0["dir_kl"]) > 0
    torch.testing.assert_close(r0["cls"], r0["dir_sse"])
    torch.testing.assert_close(r5["cls"], r5["dir_sse"] + 0.5 * r5["dir_kl"])
    torch.testing.assert_close(r20["cls"], r20["dir_sse"] + r20["dir_kl"])
    torch.testing.assert_close(r20["loss"], r20["reg"] + r20["cls"])
    # one-hot target by hand
    best = best_mode(out.loc, y, valid)
    onehot = F.one_hot(best, 3).double()
    torch.testing.assert_close(r0["dir_sse"], dirichlet_sse_loss(onehot, out.dirichlet_alpha).mean())
    soft = TrajectoryLoss("evidential", LossConfig(dirichlet_target="soft"))(out, y, valid, epoch=0)
    torch.testing.assert_close(
        soft["dir_sse"], dirichlet_sse_loss(soft_mode_target(out.loc, y, valid), out.dirichlet_alpha).mean()
    )
    with pytest.raises(ValueError):
        LossConfig(dirichlet_target="bogus")


@pytest.mark.parametrize("head", ["laplace", "evidential-reg", "evidential"])
def test_agents_without_valid_future_are_ignored(head):
    out = _random_output(head, A=5)
    y, valid = _target(A=5)
    base = TrajectoryLoss(head, LossConfig(lambda2=0.1))(out, y, valid, epoch=3)
    # append an agent with no valid step and NaN targets
    extra = _random_output(head, A=1, seed=9)
    cat = {}
    for f in ("loc", "pi", "mode_logits", "scale", "nu", "alpha", "beta", "evidence", "dirichlet_alpha"):
        a, b = getattr(out, f), getattr(extra, f)
        cat[f] = None if a is None else torch.cat([a, b])
    out2 = DecoderOutput(**cat)
    y2 = torch.cat([y, torch.full((1, 4, 2), float("nan"), dtype=y.dtype)])
    v2 = torch.cat([valid, torch.zeros(1, 4, dtype=torch.bool)])
    res = TrajectoryLoss(head, LossConfig(lambda2=0.1))(out2, y2, v2, epoch=3)
    for k in base:
        torch.testing.assert_close(res[k], base[k], msg=k)
    assert int(res["num_agents"]) == 5


@pytest.mark.parametrize("head", ["laplace", "evidential-reg", "evidential"])
def test_no_valid_agents_gives_zero_finite_loss(head):
    out = _random_output(head)
    for f in ("loc", "scale", "nu", "alpha", "beta", "mode_logits"):
        if getattr(out, f) is not None:
            getattr(out, f).requires_grad_(True)
    y = torch.zeros(5, 4, 2, dtype=torch.float64)
    res = TrajectoryLoss(head)(out, y, torch.zeros(5, 4, dtype=torch.bool))
    assert float(res["loss"].detach()) == 0.0
    res["loss"].backward()  # graph stays connected
    assert torch.isfinite(out.loc.grad).all()
