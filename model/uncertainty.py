"""Per-point, per-trajectory and per-agent uncertainty from a ``DecoderOutput`` (REFERENCE 1.3).

NIG heads (``evidential-reg``, ``evidential``), per step and coordinate:
    aleatoric = E[sigma^2] = beta / (alpha - 1),   epistemic = Var[mu] = beta / ((alpha - 1) nu)

Laplace head: aleatoric = the Laplace variance 2 b^2 (same unit, m^2, as the NIG variances), and
epistemic = 0. A single deterministic Laplace model has no notion of model uncertainty; putting 0
there (instead of inventing a proxy) keeps the Laplace U_agent a pure aleatoric score, which is what
the baseline really offers. Epistemic baselines (MC dropout, ensembles) are built elsewhere from the
spread of several models.

Aggregation:
    U_point      = (ale_x + epi_x) + (ale_y + epi_y)                              [A, K, T]
    U_traj,k     = mean_t U_point                                                 [A, K]
    u_agent_prob = sum_k p_k U_traj,k                                             [A]
    u_agent      = (1 / K) sum_k U_cls U_traj,k  = U_cls * mean_k U_traj,k         [A]
    u_top        = U_cls * U_traj,k*,  k* = argmax_k p_k                           [A]

u_top is the uncertainty of the model's own top prediction. It is what curator ranks by (see
``curator.select``): on validation data (benchmarks/u_ablation.py, docs/results/u-quality.md) the
paper's u_agent ranked errors worse than chance for a converged model (Spearman -0.30 on zara1/val),
because it averages the NIG variances of all K modes, most of which the winner-takes-all loss never
supervises, while u_top ranked them at +0.52. u_agent stays as the paper defines it.

U_cls:
    evidential head: K / S (Dirichlet vacuity, REFERENCE 1.2), in (0, 1].
    softmax heads (laplace, evidential-reg): normalised entropy H(p) / log K, in [0, 1]. Like K / S it
    is 1 for a uniform (no information) mode distribution and tends to 0 for a confident one, so the
    evidence-weighted U_agent is defined for every model; 1 - max p was rejected because it ignores
    how the remaining mass is spread and tops out at 1 - 1/K rather than 1.

Per-agent summaries (unweighted means over modes and steps of the per-point, axis-summed values):
    aleatoric_mean = mean_{k,t} (ale_x + ale_y),  epistemic_mean = mean_{k,t} (epi_x + epi_y)
so that aleatoric_mean + epistemic_mean = mean_k U_traj,k and u_agent = u_cls * (that sum).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from model.decoder import DecoderOutput


@dataclass
class AgentUncertainty:
    """All uncertainty views of one batch.

    aleatoric, epistemic: ``[A, K, T, 2]``; u_point: ``[A, K, T]``; u_traj: ``[A, K]``;
    u_cls, u_agent_prob, u_agent, u_top, aleatoric_mean, epistemic_mean: ``[A]``.
    """

    aleatoric: Tensor
    epistemic: Tensor
    u_point: Tensor
    u_traj: Tensor
    u_cls: Tensor
    u_agent_prob: Tensor
    u_agent: Tensor
    u_top: Tensor
    aleatoric_mean: Tensor
    epistemic_mean: Tensor


def nig_uncertainty(nu: Tensor, alpha: Tensor, beta: Tensor) -> tuple[Tensor, Tensor]:
    """(aleatoric, epistemic) = (beta / (alpha - 1), beta / ((alpha - 1) nu)), elementwise."""
    tiny = torch.finfo(alpha.dtype).tiny
    am1 = (alpha - 1.0).clamp(min=tiny)
    aleatoric = beta / am1
    epistemic = aleatoric / nu.clamp(min=tiny)
    return aleatoric, epistemic


def normalized_entropy(p: Tensor) -> Tensor:
    """H(p) / log K over the last axis, in [0, 1] (0 log 0 = 0). ``[..., K]`` -> ``[...]``."""
    K = p.shape[-1]
    if K < 2:
        return torch.zeros(p.shape[:-1], dtype=p.dtype, device=p.device)
    plogp = torch.where(p > 0, p * torch.log(p.clamp(min=torch.finfo(p.dtype).tiny)), torch.zeros_like(p))
    return (-plogp.sum(dim=-1) / math.log(K)).clamp(0.0, 1.0)


def compute_uncertainty(out: DecoderOutput) -> AgentUncertainty:
    """Aggregate a decoder output into point, trajectory, and agent uncertainties (see module doc)."""
    head = out.head
    if head == "laplace":
        aleatoric = 2.0 * out.scale**2
        epistemic = torch.zeros_like(aleatoric)
    else:
        aleatoric, epistemic = nig_uncertainty(out.nu, out.alpha, out.beta)

    K = out.loc.shape[1]
    if head == "evidential":
        S = out.dirichlet_alpha.sum(dim=-1)
        u_cls = K / S
    else:
        u_cls = normalized_entropy(out.pi)

    u_point = (aleatoric + epistemic).sum(dim=-1)  # [A, K, T]
    u_traj = u_point.mean(dim=-1)  # [A, K]
    u_agent_prob = (out.pi * u_traj).sum(dim=-1)
    u_agent = (u_cls.unsqueeze(-1) * u_traj).sum(dim=-1) / K
    top = out.pi.argmax(dim=-1, keepdim=True)  # [A, 1]
    u_top = u_cls * u_traj.gather(-1, top).squeeze(-1)
    return AgentUncertainty(
        aleatoric=aleatoric,
        epistemic=epistemic,
        u_point=u_point,
        u_traj=u_traj,
        u_cls=u_cls,
        u_agent_prob=u_agent_prob,
        u_agent=u_agent,
        u_top=u_top,
        aleatoric_mean=aleatoric.sum(dim=-1).mean(dim=(-2, -1)),
        epistemic_mean=epistemic.sum(dim=-1).mean(dim=(-2, -1)),
    )
