"""Sampling baselines: MC Dropout and Deep Ensembles, clustered back to K modes (REFERENCE 3).

Both baselines produce ``M = N * K`` candidate trajectories per agent (N stochastic passes of one
model with dropout on, or N independently trained models, each giving K modes). To keep minADE /
wADE comparable with a single K-mode model, each agent's candidates are clustered back to K modes
with k-means:

* cluster mean = mode (plain, unweighted mean of the member trajectories);
* cluster share = probability. By default (``share="pi"``) a candidate carries its own predicted
  mode probability divided by N, so the shares sum to 1 and identical passes / members reproduce the
  single model's modes *and* probabilities exactly; ``share="count"`` uses the member fraction
  (count / M) instead, the literal "cluster share".
* uncertainty: the within-cluster variance ``var_k = mean over members of mean_t |c_t - mode_t|^2``
  (m^2; the x and y variances summed, averaged over the T future steps: the same unit and the same
  step-averaging as the evidential ``U_traj``), and per agent ``u_agent = sum_k p_k var_k``.

k-means is batched over agents in torch (one set of Lloyd iterations for all agents at once) with
several deterministic starts, keeping per agent the one with the lowest k-means objective:

* each source's own K modes (when every source gives K modes): the modes of one pass / member are
  distinct by construction, and the other sources' candidates gather around them;
* farthest-point: the first centre is the highest-probability candidate, every further centre the
  candidate farthest (squared L2 over the whole trajectory) from the centres chosen so far.

Farthest-point alone seeds clusters on outlying (usually low-probability) modes and often ends in
a poor local minimum that averages the plausible modes together: on a 5-member ensemble of small
evidential models (synthetic corpus, 128 scenes) it gave minADE 1.36 m against 1.08-1.15 m for the
members, the multi-start 1.13 m. Empty clusters keep their previous centre and get share 0 (this
only happens when an agent has fewer than K distinct candidates).

Speed: every agent's candidates are centred on their mean (so float32 distances through the
``|x|^2 - 2 x.c + |c|^2`` expansion stay accurate), all starts of an agent share one batched
matmul per Lloyd iteration, and agents whose assignments stopped changing leave the iteration. On
one CPU thread this clusters 30 candidates of 2,000 agents in about 0.4 s (a few ms per scene,
against ~100 ms per scene for the five forward passes it follows).

Everything is in each agent's local frame, as ``DecoderOutput`` is; all models of an ensemble must
share the horizon and the feature configuration (so the frames agree).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from model.device import encode_decode, model_device
from model.decoder import DecoderOutput
from model.features import Batch

DEFAULT_PASSES = 5


@dataclass
class ClusteredPrediction:
    """K clustered modes per agent from N*K candidates.

    loc ``[A, K, T, 2]`` cluster means; pi ``[A, K]`` shares (rows sum to 1); cluster_var ``[A, K]``
    within-cluster variance (m^2, see module doc); u_agent ``[A]`` = sum_k pi_k cluster_var_k;
    assign ``[A, M]`` cluster of every candidate; counts ``[A, K]`` members per cluster;
    pass_var ``[A]`` = mean over slots k and steps of the across-pass variance of mode slot k
    (meaningful for MC dropout, whose mode slots correspond across passes; not used for U).
    """

    loc: Tensor
    pi: Tensor
    cluster_var: Tensor
    u_agent: Tensor
    assign: Tensor
    counts: Tensor
    pass_var: Tensor | None = None

    @property
    def num_modes(self) -> int:
        return int(self.loc.shape[1])


def _farthest_point_init(x: Tensor, w: Tensor, k: int) -> Tensor:
    """Indices ``[A, k]`` of initial centres: argmax weight first, then farthest points."""
    A = x.shape[0]
    rows = torch.arange(A, device=x.device)
    xx = (x * x).sum(-1)  # [A, M]
    gram = torch.bmm(x, x.transpose(1, 2))  # [A, M, M]
    d2 = (xx.unsqueeze(2) + xx.unsqueeze(1) - 2.0 * gram).clamp(min=0.0)  # pairwise squared distances
    first = torch.argmax(w, dim=1)  # ties -> lowest index (deterministic)
    idx = [first]
    d_min = d2[rows, first]  # [A, M]
    for _ in range(1, k):
        nxt = torch.argmax(d_min, dim=1)
        idx.append(nxt)
        d_min = torch.minimum(d_min, d2[rows, nxt])
    return torch.stack(idx, dim=1)


def _lloyd(x: Tensor, centres: Tensor, iters: int) -> tuple[Tensor, Tensor, Tensor]:
    """Batched Lloyd iterations of ``S`` independent starts per agent.

    ``x [A, M, D]``, ``centres [A, S, k, D]`` -> (centres ``[A, S, k, D]``, assign ``[A, S, M]``,
    squared distance of every point to its final centre ``[A, S, M]``). All starts of an agent
    share one ``[M, D] x [D, S*k]`` matmul per iteration; agents whose assignments stopped changing
    (in every start) drop out of the following iterations.
    """
    A, S, k, D = centres.shape
    M = x.shape[1]
    xx = (x * x).sum(-1, keepdim=True)  # [A, M, 1]

    def sqdist(xa: Tensor, xxa: Tensor, c: Tensor) -> Tensor:  # |x - c|^2 = |x|^2 - 2 x.c + |c|^2
        n = xa.shape[0]
        cf = c.reshape(n, S * k, D)
        d = xxa - 2.0 * torch.bmm(xa, cf.transpose(1, 2)) + (cf * cf).sum(-1).unsqueeze(1)
        return d.view(n, M, S, k)

    centres = centres.clone()
    assign = torch.full((A, M, S), -1, dtype=torch.long, device=x.device)
    active = torch.arange(A, device=x.device)
    for _ in range(max(1, iters)):
        xa, ca = x[active], centres[active]
        n = xa.shape[0]
        new_assign = torch.argmin(sqdist(xa, xx[active], ca), dim=3)  # [n, M, S]
        onehot = torch.nn.functional.one_hot(new_assign, k).to(x.dtype)  # [n, M, S, k]
        counts = onehot.sum(1)  # [n, S, k]
        sums = torch.bmm(onehot.view(n, M, S * k).transpose(1, 2), xa).view(n, S, k, D)
        centres[active] = torch.where(counts.unsqueeze(-1) > 0, sums / counts.clamp(min=1).unsqueeze(-1), ca)
        changed = (new_assign != assign[active]).flatten(1).any(1)
        assign[active] = new_assign
        active = active[changed]
        if active.numel() == 0:
            break
    dist = torch.gather(sqdist(x, xx, centres), 3, assign.unsqueeze(-1)).squeeze(-1).clamp(min=0.0)
    return centres, assign.transpose(1, 2), dist.transpose(1, 2)


def kmeans_trajectories(
    candidates: Tensor,
    weights: Tensor | None,
    k: int,
    iters: int = 25,
    init_sets: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Batched Lloyd k-means of every agent's candidate trajectories, several deterministic starts.

    Starts: the farthest-point initialisation (see module doc) plus, when given, every row of
    ``init_sets [I, k]`` (candidate indices used as initial centres, the same for all agents). All
    starts run in one batched Lloyd pass; per agent the result with the lowest k-means objective
    (sum of squared distances to the assigned centres) is kept, ties going to the earlier start
    (``init_sets`` rows first, farthest-point last).

    Args:
        candidates: ``[A, M, T, 2]`` (M >= k).
        weights: ``[A, M]`` candidate weights (pick the farthest-point start's first centre) or None.
        k: clusters per agent.
        iters: maximum Lloyd iterations (stops earlier once no assignment changes).
        init_sets: optional ``[I, k]`` int64 extra starts.
    Returns:
        (centres ``[A, k, T, 2]``, assign ``[A, M]`` int64, counts ``[A, k]`` float).
    """
    A, M, T, C = candidates.shape
    if M < k:
        raise ValueError(f"need at least k={k} candidates per agent, got {M}")
    if A == 0:
        return (
            candidates.new_zeros((0, k, T, C)),
            torch.zeros((0, M), dtype=torch.long),
            candidates.new_zeros((0, k)),
        )
    # centre every agent's candidates on their mean (small magnitudes: float32 distances via the
    # |x|^2 - 2 x.c + |c|^2 expansion stay accurate), cluster, shift the centres back
    dtype = torch.promote_types(candidates.dtype, torch.float32)
    flat = candidates.reshape(A, M, T * C).to(dtype)
    mean = flat.mean(1, keepdim=True)
    x = flat - mean
    w = weights if weights is not None else torch.zeros(A, M, dtype=dtype, device=x.device)
    starts = [] if init_sets is None else [row.to(torch.long).expand(A, k) for row in init_sets]
    starts.append(_farthest_point_init(x, w.to(dtype), k))
    init = torch.stack(starts, 1)  # [A, S, k] candidate indices
    n_start = init.shape[1]
    centres0 = torch.gather(x, 1, init.reshape(A, n_start * k, 1).expand(-1, -1, T * C))
    centres, assign, dist = _lloyd(x, centres0.view(A, n_start, k, T * C), iters)
    best = torch.argmin(dist.sum(-1), dim=1)  # [A]; first minimum -> earlier start on ties
    rows = torch.arange(A, device=x.device)
    centres, assign = centres[rows, best] + mean, assign[rows, best]
    counts = torch.nn.functional.one_hot(assign, k).to(dtype).sum(1)
    return centres.reshape(A, k, T, C).to(candidates.dtype), assign, counts.to(candidates.dtype)


def cluster_candidates(
    candidates: Tensor, cand_pi: Tensor, k: int, num_sources: int, share: str = "pi", iters: int = 25
) -> ClusteredPrediction:
    """Cluster ``[A, N*K', T, 2]`` candidates (probabilities ``cand_pi [A, N*K']``, each source's
    rows summing to 1) from ``num_sources`` = N passes / members back to ``k`` modes."""
    if share not in ("pi", "count"):
        raise ValueError(f"share must be 'pi' or 'count', got {share!r}")
    A, M, T, _ = candidates.shape
    init_sets = None
    if M == num_sources * k and num_sources > 1:  # every source's own k modes are a natural start
        init_sets = torch.arange(M, device=candidates.device).view(num_sources, k)
    centres, assign, counts = kmeans_trajectories(candidates, cand_pi, k, iters=iters, init_sets=init_sets)
    onehot = torch.nn.functional.one_hot(assign, k).to(candidates.dtype)  # [A, M, k]
    if share == "pi":
        pi = torch.einsum("amk,am->ak", onehot, cand_pi.to(candidates.dtype)) / float(num_sources)
    else:
        pi = counts / float(M)
    pi = pi / pi.sum(-1, keepdim=True).clamp(min=torch.finfo(pi.dtype).tiny)
    member_centre = torch.gather(centres, 1, assign[:, :, None, None].expand(A, M, T, 2))  # [A, M, T, 2]
    sq = ((candidates - member_centre) ** 2).sum(-1).mean(-1)  # [A, M]: mean_t |c_t - mode_t|^2
    var = torch.einsum("amk,am->ak", onehot, sq) / counts.clamp(min=1)
    return ClusteredPrediction(
        loc=centres, pi=pi, cluster_var=var, u_agent=(pi * var).sum(-1), assign=assign, counts=counts
    )


def _stack_outputs(outs: Sequence[DecoderOutput]) -> tuple[Tensor, Tensor, Tensor]:
    """Candidates ``[A, N*K, T, 2]``, their probabilities ``[A, N*K]``, and slot variance ``[A]``."""
    locs = torch.stack([o.loc for o in outs], dim=1)  # [A, N, K, T, 2]
    pis = torch.stack([o.pi for o in outs], dim=1)  # [A, N, K]
    A, N, K, T, _ = locs.shape
    slot_var = locs.var(dim=1, unbiased=False).sum(-1).mean(dim=(-2, -1)) if N > 1 else locs.new_zeros(A)
    return locs.reshape(A, N * K, T, 2), pis.reshape(A, N * K), slot_var


@torch.no_grad()
def mc_dropout_outputs(
    model: torch.nn.Module, batch: Batch, passes: int = DEFAULT_PASSES, seed: int = 0, dropout: bool = True
) -> list[DecoderOutput]:
    """``passes`` forward passes of ``model`` with only its dropout layers in training mode.

    The dropout masks come from a private, seeded RNG stream (``torch.random.fork_rng``), so the
    result is reproducible and the caller's global RNG is untouched. With ``dropout=False`` the
    passes are deterministic (eval mode), which the tests use as the control.
    """
    was_training = model.training
    model.eval()
    _set_dropout(model, dropout)
    outs = []
    try:
        dev = model_device(model)
        with torch.random.fork_rng(devices=[dev] if dev.type == "cuda" else []):
            torch.manual_seed(seed)
            for _ in range(passes):
                outs.append(encode_decode(model, batch)[2])
    finally:
        _set_dropout(model, False)
        model.train(was_training)
    return outs


def _set_dropout(model: torch.nn.Module, on: bool) -> None:
    if hasattr(model, "enable_mc_dropout"):
        model.enable_mc_dropout(on)
        return
    for m in model.modules():
        if isinstance(m, torch.nn.Dropout):
            m.train(on)


@torch.no_grad()
def mc_dropout_predict(
    model: torch.nn.Module,
    batch: Batch,
    passes: int = DEFAULT_PASSES,
    seed: int = 0,
    share: str = "pi",
    k: int | None = None,
) -> ClusteredPrediction:
    """MC Dropout baseline: N dropout passes -> N*K candidates -> K k-means modes + variance U."""
    outs = mc_dropout_outputs(model, batch, passes=passes, seed=seed)
    cand, cand_pi, slot_var = _stack_outputs(outs)
    res = cluster_candidates(cand, cand_pi, k or outs[0].num_modes, passes, share=share)
    res.pass_var = slot_var
    return res


@torch.no_grad()
def ensemble_outputs(models: Sequence[torch.nn.Module], batch: Batch) -> list[DecoderOutput]:
    outs = []
    for m in models:
        m.eval()
        outs.append(encode_decode(m, batch)[2])
    return outs


@torch.no_grad()
def ensemble_predict(
    models: Sequence[torch.nn.Module], batch: Batch, share: str = "pi", k: int | None = None
) -> ClusteredPrediction:
    """Deep Ensemble baseline: each member's K modes -> N*K candidates -> K k-means modes + U."""
    if not models:
        raise ValueError("an ensemble needs at least one model")
    outs = ensemble_outputs(models, batch)
    return cluster_from_outputs(outs, k=k, share=share)


def cluster_from_outputs(
    outs: Sequence[DecoderOutput], k: int | None = None, share: str = "pi"
) -> ClusteredPrediction:
    """Cluster already computed outputs (passes or members) back to ``k`` (default: their K) modes."""
    cand, cand_pi, slot_var = _stack_outputs(outs)
    res = cluster_candidates(cand, cand_pi, k or outs[0].num_modes, len(outs), share=share)
    res.pass_var = slot_var
    return res


__all__ = [
    "DEFAULT_PASSES",
    "ClusteredPrediction",
    "cluster_candidates",
    "cluster_from_outputs",
    "ensemble_outputs",
    "ensemble_predict",
    "kmeans_trajectories",
    "mc_dropout_outputs",
    "mc_dropout_predict",
]
