"""Training losses for the three decoder heads (REFERENCE sections 1 and 2).

Every elementwise function returns an unreduced tensor with the broadcast shape of its inputs, so
it can be read next to its formula; ``TrajectoryLoss`` does the masking and reduction.

Shapes: A agents, K modes, T future steps, 2 coordinates.

Design choices (defaults of ``LossConfig``):

* ``lambda1 = 0.01``: weight of the evidence regulariser L_R. Amini et al.'s toy value; positions are
  in metres with errors of O(1 m) like the toy problem, whereas 0.2 (depth) strongly suppresses
  evidence and with it the spread of epistemic values we rank on.
* ``lambda2 = 0.0``: weight of the NIG KL to the zero-evidence prior. The paper's loss is
  L_nll + lambda1 L_R; the KL is implemented and logged but off by default (L_R already plays its
  role; Amini et al. also default to L_R).
* NIG prior m0 (for L_KL): gamma0 = gamma, nu0 = omega, alpha0 = 1 + omega, beta0 = beta with
  omega = 0.01, as in Amini et al.'s reference code. A literal zero-evidence NIG (nu = 0, alpha = 1)
  is improper and its KL is infinite; with gamma0 = gamma and beta0 = beta the location and scale
  terms vanish and the KL only penalises evidence (nu, alpha) away from ~0. As in that code the
  KL is multiplied by |y - gamma| (penalise evidence where the error is large), switchable with
  ``nig_kl_error_weighted``.
* ``lambda3 = 0.1`` with annealing ``min(1, epoch / anneal_epochs)``, ``anneal_epochs = 10``
  (Sensoy et al. use 1.0). With K = 20 modes and a one-hot winner the misleading-evidence KL at
  1.0 drives the mode evidence to ~0 (S ~ K); at 0.1 U_top ranked validation errors better in 3 of
  3 seeds (Spearman 0.533 vs 0.500 at the final epoch) and the paper's U_agent is no longer
  inverted; at 0 the evidence grows where errors are large and U inverts (-0.42).
  docs/results/u-ablation-training.md.
* ``lambda4 = 1.0``: classification weight; applied to the soft-target CE of the softmax heads as
  well, so the Laplace head reproduces HiVT's loss (reg + cls) exactly at the default.
* ``dirichlet_target = "onehot"``: the Dirichlet is trained on the one-hot best mode (Sensoy's
  formulation; the evidence then counts "this mode was the winner"). ``"soft"`` uses HiVT's soft
  target softmax(-l2 / valid steps) instead, which is smoother when several modes are equally good.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from model.decoder import HEADS, DecoderOutput

_LOG_PI = math.log(math.pi)


# --------------------------------------------------------------------------------------------
# NIG evidential regression (REFERENCE 1.1)
# --------------------------------------------------------------------------------------------

def nig_nll(y: Tensor, gamma: Tensor, nu: Tensor, alpha: Tensor, beta: Tensor) -> Tensor:
    """Negative log-likelihood of y under the NIG's Student-t marginal (elementwise).

        Omega = 2 beta (1 + nu)
        L_nll = 0.5 log(pi / nu) - alpha log(Omega) + (alpha + 0.5) log(nu (y - gamma)^2 + Omega)
                + lgamma(alpha) - lgamma(alpha + 0.5)

    Computed in log space: log(nu (y-gamma)^2 + Omega) = log(Omega) + log1p(nu (y-gamma)^2 / Omega),
    so ``- alpha log(Omega) + (alpha + 0.5) log(...)`` = ``0.5 log(Omega) + (alpha + 0.5) log1p(...)``.
    Equals ``-scipy.stats.t.logpdf(y, 2 alpha, gamma, sqrt(beta (1 + nu) / (nu alpha)))``.
    """
    log_omega = math.log(2.0) + torch.log(beta) + torch.log1p(nu)
    z = nu * (y - gamma) ** 2 * torch.exp(-log_omega)
    return (
        0.5 * (_LOG_PI - torch.log(nu))
        + 0.5 * log_omega
        + (alpha + 0.5) * torch.log1p(z)
        + torch.lgamma(alpha)
        - torch.lgamma(alpha + 0.5)
    )


def nig_evidence_reg(y: Tensor, gamma: Tensor, nu: Tensor, alpha: Tensor) -> Tensor:
    """Evidence regulariser L_R = |y - gamma| * (2 nu + alpha) (elementwise)."""
    return (y - gamma).abs() * (2.0 * nu + alpha)


def nig_kl(
    g1: Tensor, n1: Tensor, a1: Tensor, b1: Tensor,
    g2: Tensor, n2: Tensor, a2: Tensor, b2: Tensor,
) -> Tensor:
    """KL(NIG(g1, n1, a1, b1) || NIG(g2, n2, a2, b2)), closed form (elementwise).

        0.5 (a1 / b1) n2 (g2 - g1)^2 + 0.5 n2 / n1 - 0.5 log(n2 / n1) - 0.5
        + a2 log(b1 / b2) - (lgamma(a1) - lgamma(a2)) + (a1 - a2) digamma(a1) - (b1 - b2) a1 / b1

    The first term uses E[1 / sigma^2] = a1 / b1 under InvGamma(a1, b1); the aamini repository's
    (a1 - 1) / b1 is wrong (see tests).
    """
    return (
        0.5 * (a1 / b1) * n2 * (g2 - g1) ** 2
        + 0.5 * n2 / n1
        - 0.5 * (torch.log(n2) - torch.log(n1))
        - 0.5
        + a2 * (torch.log(b1) - torch.log(b2))
        - (torch.lgamma(a1) - torch.lgamma(a2))
        + (a1 - a2) * torch.digamma(a1)
        - (b1 - b2) * a1 / b1
    )


def nig_kl_to_prior(gamma: Tensor, nu: Tensor, alpha: Tensor, beta: Tensor, omega: float = 0.01) -> Tensor:
    """KL(NIG(gamma, nu, alpha, beta) || m0) with the near-zero-evidence prior
    m0 = NIG(gamma, omega, 1 + omega, beta) (see module docstring). Elementwise."""
    n2 = torch.full_like(nu, omega)
    a2 = torch.full_like(alpha, 1.0 + omega)
    return nig_kl(gamma, nu, alpha, beta, gamma, n2, a2, beta)


# --------------------------------------------------------------------------------------------
# HiVT baseline (REFERENCE 2)
# --------------------------------------------------------------------------------------------

def laplace_nll(y: Tensor, loc: Tensor, scale: Tensor) -> Tensor:
    """Laplace negative log-likelihood log(2 b) + |y - mu| / b (elementwise)."""
    return torch.log(2.0 * scale) + (y - loc).abs() / scale


def soft_target_cross_entropy(logits: Tensor, target: Tensor) -> Tensor:
    """sum_k -target_k log softmax(logits)_k.  logits, target: ``[A, K]`` -> ``[A]``."""
    return -(target * F.log_softmax(logits, dim=-1)).sum(dim=-1)


def mode_l2(loc: Tensor, y: Tensor, valid: Tensor) -> Tensor:
    """Summed L2 displacement over valid future steps per mode.

    Args:
        loc: ``[A, K, T, 2]``; y: ``[A, T, 2]``; valid: bool ``[A, T]``.
    Returns:
        ``[A, K]``: sum_t valid_t * ||loc_kt - y_t||_2.
    """
    diff = loc - y.unsqueeze(1)
    dist = torch.linalg.vector_norm(diff, dim=-1)  # [A, K, T]
    return torch.where(valid.unsqueeze(1), dist, torch.zeros_like(dist)).sum(dim=-1)


def best_mode(loc: Tensor, y: Tensor, valid: Tensor) -> Tensor:
    """HiVT's winner: argmin over k of the summed L2 over valid steps.  Returns long ``[A]``."""
    return mode_l2(loc, y, valid).argmin(dim=-1)


def soft_mode_target(loc: Tensor, y: Tensor, valid: Tensor) -> Tensor:
    """HiVT's soft target softmax_k(-summed L2 / number of valid steps), detached.  ``[A, K]``.
    Agents without any valid step get a uniform target (they are masked out of the loss anyway)."""
    n_valid = valid.sum(dim=-1).clamp(min=1).to(loc.dtype)  # [A]
    return F.softmax(-mode_l2(loc, y, valid) / n_valid.unsqueeze(-1), dim=-1).detach()


# --------------------------------------------------------------------------------------------
# Dirichlet evidential classification over modes (REFERENCE 1.2)
# --------------------------------------------------------------------------------------------

def dirichlet_sse_loss(y: Tensor, alpha: Tensor) -> Tensor:
    """Sensoy's expected squared error sum_k (y_k - p_k)^2 + p_k (1 - p_k) / (S + 1).

    Args:
        y: ``[..., K]`` one-hot or soft target; alpha: ``[..., K]`` Dirichlet parameters.
    Returns:
        ``[...]``.
    """
    S = alpha.sum(dim=-1, keepdim=True)
    p = alpha / S
    return ((y - p) ** 2 + p * (1.0 - p) / (S + 1.0)).sum(dim=-1)


def dirichlet_kl_uniform(alpha: Tensor) -> Tensor:
    """KL(Dir(alpha) || Dir(1, ..., 1)), closed form.  ``[..., K]`` -> ``[...]``.

        lgamma(S) - sum_k lgamma(a_k) - lgamma(K) + sum_k (a_k - 1)(digamma(a_k) - digamma(S))
    """
    K = alpha.shape[-1]
    S = alpha.sum(dim=-1, keepdim=True)
    return (
        torch.lgamma(S.squeeze(-1))
        - torch.lgamma(alpha).sum(dim=-1)
        - math.lgamma(K)
        + ((alpha - 1.0) * (torch.digamma(alpha) - torch.digamma(S))).sum(dim=-1)
    )


def misleading_evidence_kl(y: Tensor, alpha: Tensor) -> Tensor:
    """KL(Dir(alpha_tilde) || Dir(1)) with alpha_tilde = y + (1 - y) alpha: the evidence left on the
    non-target modes.  ``[..., K]`` -> ``[...]``."""
    alpha_tilde = y + (1.0 - y) * alpha
    return dirichlet_kl_uniform(alpha_tilde)


def annealing_coefficient(epoch: int, anneal_epochs: int = 10) -> float:
    """min(1, epoch / anneal_epochs) (Sensoy et al.); 1 when anneal_epochs <= 0."""
    if anneal_epochs <= 0:
        return 1.0
    return min(1.0, max(0.0, float(epoch)) / float(anneal_epochs))


# --------------------------------------------------------------------------------------------
# Combined loss
# --------------------------------------------------------------------------------------------

@dataclass
class LossConfig:
    """Loss weights; see the module docstring for why each default was chosen.

    lambda1: weight of L_R (NIG evidence regulariser).
    lambda2: weight of L_KL (NIG KL to the near-zero-evidence prior).
    lambda3: weight of the Dirichlet misleading-evidence KL (times the annealing coefficient).
    lambda4: weight of the classification loss (soft-target CE or Dirichlet SSE + KL).
    anneal_epochs: annealing length for lambda3.
    dirichlet_target: "onehot" (best mode) or "soft" (HiVT's soft target).
    nig_prior_omega: nu0 = omega, alpha0 = 1 + omega of the KL prior.
    nig_kl_error_weighted: multiply the NIG KL by |y - gamma| (Amini et al.'s code).
    """

    lambda1: float = 0.01
    lambda2: float = 0.0
    lambda3: float = 0.1
    lambda4: float = 1.0
    anneal_epochs: int = 10
    dirichlet_target: str = "onehot"
    nig_prior_omega: float = 0.01
    nig_kl_error_weighted: bool = True

    def __post_init__(self) -> None:
        if self.dirichlet_target not in ("onehot", "soft"):
            raise ValueError(f"dirichlet_target must be 'onehot' or 'soft', got {self.dirichlet_target!r}")


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of x over the True entries of mask (same shape); 0 when the mask is empty.
    Uses where() rather than multiplication so inf/NaN at masked entries cannot leak."""
    x = torch.where(mask, x, torch.zeros_like(x))
    return x.sum() / mask.sum().clamp(min=1).to(x.dtype)


class TrajectoryLoss(nn.Module):
    """Winner-takes-all regression on the best mode plus a mode-classification loss.

    * laplace:        L = mean Laplace NLL (best mode) + lambda4 * soft-target CE        (HiVT)
    * evidential-reg: L = mean [L_nll + lambda1 L_R + lambda2 L_KL] (best mode) + lambda4 * CE
    * evidential:     same regression + lambda4 * mean [SSE + lambda3 * anneal * KL_misleading]

    Regression terms are averaged over all valid (agent, step, coordinate) elements of the best
    mode, pooled over the batch (as HiVT's LaplaceNLLLoss with reduction="mean"); classification
    terms are averaged over agents with at least one valid future step. Agents with no valid step
    contribute nothing. The best mode and soft target are computed without gradient.
    """

    def __init__(self, head: str, config: LossConfig | None = None) -> None:
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; expected one of {HEADS}")
        self.head = head
        self.config = config if config is not None else LossConfig()

    def forward(self, out: DecoderOutput, y: Tensor, valid: Tensor, epoch: int = 0) -> dict[str, Tensor]:
        """
        Args:
            out: decoder output (``[A, K, ...]``).
            y: ``[A, T, 2]`` ground-truth future in the agent frame (values at invalid steps ignored,
               may be NaN).
            valid: bool ``[A, T]``.
            epoch: current epoch (for the Dirichlet KL annealing).
        Returns:
            dict with scalar tensors "loss", "reg", "cls", "nll", "evreg", "kl", "ce", "dir_sse",
            "dir_kl", "anneal" and "num_agents".
        """
        cfg = self.config
        valid = valid.bool()
        loc = out.loc
        A, K = loc.shape[:2]
        y = torch.where(valid.unsqueeze(-1), y, torch.zeros_like(y))  # scrub NaNs at invalid steps
        agent_mask = valid.any(dim=-1)  # [A]
        zero = loc.new_zeros(())  # value of the components a head does not use

        with torch.no_grad():
            best = best_mode(loc, y, valid)  # [A]
            soft = soft_mode_target(loc, y, valid)  # [A, K]
        idx = torch.arange(A, device=loc.device)

        def pick(t: Tensor) -> Tensor:  # [A, K, T, 2] -> best mode [A, T, 2]
            return t[idx, best]

        point_mask = valid.unsqueeze(-1).expand_as(y)  # [A, T, 2]
        mu = pick(loc)

        nll = evreg = kl = ce = dir_sse = dir_kl = zero
        anneal = annealing_coefficient(epoch, cfg.anneal_epochs)

        if self.head == "laplace":
            nll = _masked_mean(laplace_nll(y, mu, pick(out.scale)), point_mask)
            reg = nll
        else:
            nu, alpha, beta = pick(out.nu), pick(out.alpha), pick(out.beta)
            nll = _masked_mean(nig_nll(y, mu, nu, alpha, beta), point_mask)
            evreg = _masked_mean(nig_evidence_reg(y, mu, nu, alpha), point_mask)
            reg = nll + cfg.lambda1 * evreg
            if cfg.lambda2 != 0.0:
                kl_el = nig_kl_to_prior(mu, nu, alpha, beta, cfg.nig_prior_omega)
                if cfg.nig_kl_error_weighted:
                    kl_el = (y - mu).abs() * kl_el
                kl = _masked_mean(kl_el, point_mask)
                reg = reg + cfg.lambda2 * kl

        if self.head in ("laplace", "evidential-reg"):
            ce = _masked_mean(soft_target_cross_entropy(out.mode_logits, soft), agent_mask)
            cls = ce
        else:
            target = F.one_hot(best, K).to(loc.dtype) if cfg.dirichlet_target == "onehot" else soft
            dalpha = out.dirichlet_alpha
            dir_sse = _masked_mean(dirichlet_sse_loss(target, dalpha), agent_mask)
            dir_kl = _masked_mean(misleading_evidence_kl(target, dalpha), agent_mask)
            cls = dir_sse + cfg.lambda3 * anneal * dir_kl

        loss = reg + cfg.lambda4 * cls
        return {
            "loss": loss,
            "reg": reg,
            "cls": cls,
            "nll": nll,
            "evreg": evreg,
            "kl": kl,
            "ce": ce,
            "dir_sse": dir_sse,
            "dir_kl": dir_kl,
            "anneal": torch.as_tensor(anneal, dtype=loc.dtype, device=loc.device),
            "num_agents": agent_mask.sum(),
        }
