"""HiVT local encoder: agent-agent attention at every observed step, temporal transformer,
agent-lane attention (ZikangZhou/HiVT, models/local_encoder.py; REFERENCE 2).

The official code loops over the observed steps in Python and runs one PyTorch-Geometric message
passing per step. Here all steps (and all scenes of a batch) go through one set of tensor ops:

* Neighbour lists are built per group of scenes from dense padded masks and stored as "ELL"
  rows: receiver r (an agent at one step) has ``deg[r]`` neighbours in ``nbr[r, :deg[r]]``; rows are
  processed in chunks of about ``chunk_edges`` edges so the per-edge tensors stay in cache.
* Attention is *factorised* so that no per-edge key or value projection is ever computed:
  ``q_h . (W_k e + b_k) = (W_k,h^T q_h) . e + const`` (the constant cancels in the softmax) and
  ``sum_j a_j (W_v e_j + b_v) = W_v (sum_j a_j e_j) + b_v sum_j a_j``. The per-edge work is a
  ``[deg, D] x [D, H]`` product for the scores and a ``[H, deg] x [deg, D]`` one for the weighted
  sum instead of two ``D x D`` projections; the edge embedding's final LayerNorm gain/bias folds
  into the same formulas. It is the same function as HiVT's (checked against an edge-list
  re-implementation in tests/model/test_backbone.py).
* The temporal transformer's last layer only evaluates the CLS query (with the causal mask nothing
  else can reach the output).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from model.embedding import MultipleInputEmbedding, SingleInputEmbedding, init_weights
from model.features import NUM_TURN_DIRECTIONS, Batch
from storage.scenario import LaneType

DEFAULT_CHUNK_EDGES = 16384  # edges per chunk of the edge pipeline (~4 MiB per [E, 64] tensor)
DEFAULT_MASK_BUDGET = 1 << 22  # dense (receiver, candidate) pairs per scene group for masks


# ------------------------------------------------------------------------------------------------
# neighbour lists
# ------------------------------------------------------------------------------------------------
def ell_from_mask(mask: Tensor, nbr_index: Tensor) -> tuple[Tensor, Tensor]:
    """Left-packed neighbour lists from a dense receiver x candidate mask.

    Args:
        mask: bool ``[R, C]``, True where candidate c is a neighbour of receiver r.
        nbr_index: int64 ``[R, C]`` (or broadcastable) global index of candidate c for receiver r.
    Returns:
        nbr: int64 ``[R, Dmax]`` neighbour indices (0 in unused slots), deg: int64 ``[R]``.
    """
    R = mask.shape[0]
    deg = mask.sum(dim=1)
    dmax = int(deg.max()) if R else 0
    nbr = torch.zeros(R, dmax, dtype=torch.long, device=mask.device)
    if dmax == 0:
        return nbr, deg
    r, c = mask.nonzero(as_tuple=True)
    start = torch.cumsum(deg, 0) - deg
    col = torch.arange(r.shape[0], device=mask.device) - start[r]
    nbr[r, col] = nbr_index.expand(mask.shape)[r, c]
    return nbr, deg


def scene_groups(cost: list[int], budget: int) -> list[tuple[int, int]]:
    """Split scenes 0..B-1 into consecutive groups whose summed ``cost`` stays within ``budget``
    (a scene larger than the budget gets its own group)."""
    groups, b0, acc = [], 0, 0
    for b, c in enumerate(cost):
        if b > b0 and acc + c > budget:
            groups.append((b0, b))
            b0, acc = b, 0
        acc += c
    if cost:
        groups.append((b0, len(cost)))
    return groups


def row_chunks(deg: Tensor, chunk_edges: int) -> Iterator[tuple[int, int, int]]:
    """(start, end, max degree) of consecutive row chunks holding about ``chunk_edges`` slots."""
    R = deg.shape[0]
    if R == 0:
        return
    dmax = max(int(deg.max()), 1)
    rows = max(1, chunk_edges // dmax)
    for s in range(0, R, rows):
        e = min(R, s + rows)
        yield s, e, int(deg[s:e].max())


def _rot_mats(theta: Tensor) -> tuple[Tensor, Tensor]:
    return torch.cos(theta), torch.sin(theta)


def edge_input_maps(cos: Tensor, sin: Tensor, centre: Tensor) -> tuple[Tensor, Tensor]:
    """Per-receiver affine map taking a neighbour row ``[v, p]`` (4 numbers: a vector and a
    position, scene frame) to the fused embedding input ``[R^T v, 1, R^T (p - c), 1]`` (6 numbers)
    where R is the receiver's rotation and c its position.

    Returns M ``[R, 4, 6]`` and offset ``[R, 1, 6]`` for ``torch.baddbmm(offset, rows, M)``.
    """
    R = cos.shape[0]
    M = cos.new_zeros(R, 4, 6)
    # row-vector convention: out = in @ M ; R^T v = (c vx + s vy, -s vx + c vy)
    M[:, 0, 0], M[:, 1, 0], M[:, 0, 1], M[:, 1, 1] = cos, sin, -sin, cos
    M[:, 2, 3], M[:, 3, 3], M[:, 2, 4], M[:, 3, 4] = cos, sin, -sin, cos
    off = cos.new_zeros(R, 1, 6)
    off[:, 0, 2] = 1.0
    off[:, 0, 5] = 1.0
    off[:, 0, 3] = -(cos * centre[:, 0] + sin * centre[:, 1])
    off[:, 0, 4] = sin * centre[:, 0] - cos * centre[:, 1]
    return M, off


def factorised_queries(q: Tensor, lin_k: nn.Linear, edge_norm: nn.LayerNorm) -> Tensor:
    """Per-head keys folded into the queries: ``q [R, H, d]`` -> ``[R, H, D]`` with
    ``qk[r, h] = edge_norm.weight * (W_k,h^T q[r, h]) / sqrt(d)``, so that the score against an edge
    embedding ``e = g * n + beta`` is ``qk . n`` up to a per-(r, h) constant (which, like the key
    bias, cancels in the softmax)."""
    R, H, d = q.shape
    D = lin_k.weight.shape[1]
    qk = torch.bmm(q.transpose(0, 1), lin_k.weight.view(H, d, D))  # [H, R, D]
    return (qk * (edge_norm.weight / math.sqrt(d))).transpose(0, 1).contiguous()


def factorised_values(ae: Tensor, asum: Tensor, lin_v: nn.Linear, edge_norm: nn.LayerNorm) -> Tensor:
    """``sum_j alpha_j (W_v e_j + b_v)`` per head from ``ae [R, H, D] = sum_j alpha_j n_j`` and
    ``asum [R, H] = sum_j alpha_j`` (``e = g * n + beta``). Returns ``[R, H * d]``."""
    R, H, D = ae.shape
    d = lin_v.weight.shape[0] // H
    ae = torch.addcmul(ae * edge_norm.weight, asum[..., None], edge_norm.bias)  # [R, H, D]
    wv = lin_v.weight.view(H, d, D).transpose(1, 2)  # [H, D, d]
    out = torch.bmm(ae.transpose(0, 1), wv).transpose(0, 1)  # [R, H, d]
    out = torch.addcmul(out, asum[..., None], lin_v.bias.view(H, d))
    return out.reshape(R, H * d)


# ------------------------------------------------------------------------------------------------
# the shared attention block
# ------------------------------------------------------------------------------------------------
class GatedEdgeAttention(nn.Module):
    """HiVT's attention block with edge-conditioned keys/values and a gated update:

        m  = sum_j softmax_j(q_i . k_ij) v_ij                      (k, v from the edge embedding)
        z' = m + sigmoid(W_ih m + W_hh z) * (W_self z - m)         (z = LayerNorm'd receiver)
        x  = x + Dropout(W_out z');  x = x + MLP(LayerNorm(x))     (4x MLP)

    evaluated in the factorised form described in the module docstring.
    """

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.lin_q = nn.Linear(embed_dim, embed_dim)
        self.lin_k = nn.Linear(embed_dim, embed_dim)
        self.lin_v = nn.Linear(embed_dim, embed_dim)
        self.lin_self = nn.Linear(embed_dim, embed_dim)
        self.attn_drop = nn.Dropout(dropout)
        self.lin_ih = nn.Linear(embed_dim, embed_dim)
        self.lin_hh = nn.Linear(embed_dim, embed_dim)
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.proj_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, embed_dim * 4),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(embed_dim * 4, embed_dim),
            nn.Dropout(dropout),
        )

    # -- factorised attention pieces ------------------------------------------------------------
    def edge_queries(self, zn: Tensor, edge_norm: nn.LayerNorm) -> Tensor:
        """``[R, D]`` normalised receivers -> ``[R, H, D]`` (see :func:`factorised_queries`)."""
        q = self.lin_q(zn).view(zn.shape[0], self.num_heads, -1)
        return factorised_queries(q, self.lin_k, edge_norm)

    def attend(self, y: Tensor, rstd: Tensor, deg: Tensor, qk: Tensor) -> tuple[Tensor, Tensor]:
        """Softmax attention of receivers over their neighbour slots.

        Args:
            y: ``[Rc, S, D]`` centred edge embeddings, S = slots; the normalised (un-scaled)
                embedding is ``n = y * rstd``.
            rstd: ``[Rc, S]``.
            deg: ``[Rc]`` valid slots per row (slots >= deg are padding).
            qk: ``[Rc, H, D]`` from :meth:`edge_queries`.
        Returns:
            ae ``[Rc, H, D]`` = sum_j alpha_j n_j, asum ``[Rc, H]`` = sum_j alpha_j.
        """
        S = y.shape[1]
        r = rstd[:, None, :]
        s = torch.bmm(qk, y.transpose(1, 2)).mul_(r)  # [Rc, H, S]
        pad = torch.arange(S, device=y.device)[None, :] >= deg[:, None]  # [Rc, S]
        s = s.masked_fill_(pad[:, None, :], torch.finfo(s.dtype).min)
        alpha = torch.softmax(s, dim=-1)
        if bool((deg == 0).any()):
            alpha = alpha * (deg > 0).to(alpha.dtype)[:, None, None]
        alpha = self.attn_drop(alpha)
        return torch.bmm(alpha * r, y), alpha.sum(dim=-1)

    def edge_values(self, ae: Tensor, asum: Tensor, edge_norm: nn.LayerNorm) -> Tensor:
        """Aggregated messages ``[R, D]`` (see :func:`factorised_values`)."""
        return factorised_values(ae, asum, self.lin_v, edge_norm)

    def gated_update(self, x: Tensor, zn: Tensor, m: Tensor) -> Tensor:
        """Residual gated update of ``x`` (``zn = norm1(x)``, ``m`` aggregated messages) + MLP."""
        gate = torch.sigmoid(self.lin_ih(m) + self.lin_hh(zn))
        z = m + gate * (self.lin_self(zn) - m)
        x = x + self.proj_drop(self.out_proj(z))
        return x + self.mlp(self.norm2(x))


# ------------------------------------------------------------------------------------------------
# (a) agent-agent attention at every observed step
# ------------------------------------------------------------------------------------------------
class AAEncoder(GatedEdgeAttention):
    """Agent-agent interaction at each observed step.

    Receiver = agent i at step t (valid), neighbours = other agents of the scene valid at t within
    ``local_radius``. Centre input = x_i[t] rotated into i's frame (a learnable BOS token at the
    first valid step of a run); neighbour input = [x_j[t], p_j[t] - p_i[t]] rotated into i's frame.
    """

    def __init__(
        self,
        historical_steps: int,
        embed_dim: int,
        num_heads: int = 8,
        dropout: float = 0.1,
        local_radius: float | None = 50.0,
        chunk_edges: int = DEFAULT_CHUNK_EDGES,
        mask_budget: int = DEFAULT_MASK_BUDGET,
    ) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.historical_steps = historical_steps
        self.local_radius = local_radius
        self.chunk_edges = chunk_edges
        self.mask_budget = mask_budget
        self.center_embed = SingleInputEmbedding(2, embed_dim)
        self.nbr_embed = MultipleInputEmbedding([2, 2], embed_dim)
        self.bos_token = nn.Parameter(torch.empty(historical_steps, embed_dim))
        self.apply(init_weights)
        nn.init.normal_(self.bos_token, mean=0.0, std=0.02)

    def neighbours(self, batch: Batch, b0: int, b1: int) -> tuple[Tensor, Tensor, Tensor]:
        """Receivers and neighbour lists of scenes b0..b1-1.

        Returns rows ``[R_g]`` (flat agent-step index a*T + t of each valid receiver, ascending),
        nbr ``[R_g, Dmax]`` (flat agent-step index of each neighbour), deg ``[R_g]``.
        """
        T = batch.num_observed
        ptr = batch.agent_ptr
        a0, a1 = int(ptr[b0]), int(ptr[b1])
        n = int((ptr[b0 + 1 : b1 + 1] - ptr[b0:b1]).max())
        nb = b1 - b0
        dev = batch.x.device
        bl = batch.batch[a0:a1] - b0
        sl = batch.agent_slot[a0:a1]
        valid = batch.obs_valid[a0:a1]  # [Ag, T]
        P = batch.positions.new_zeros(nb, n, T, 2)
        V = torch.zeros(nb, n, T, dtype=torch.bool, device=dev)
        gidx = torch.zeros(nb, n, dtype=torch.long, device=dev)
        P[bl, sl] = batch.positions[a0:a1]
        V[bl, sl] = valid
        gidx[bl, sl] = torch.arange(a0, a1, device=dev)
        P = P.transpose(1, 2)  # [nb, T, n, 2]
        V = V.transpose(1, 2)  # [nb, T, n]
        # receivers in (agent, step) order
        ra, rt = valid.nonzero(as_tuple=True)  # local agent, step
        rb, rs = bl[ra], sl[ra]
        pi = P[rb, rt, rs]  # [R, 2]
        pj = P[rb, rt]  # [R, n, 2]
        m = V[rb, rt]  # [R, n]
        m[torch.arange(ra.shape[0], device=dev), rs] = False  # no self edges
        if self.local_radius is not None:
            m &= ((pj - pi[:, None, :]) ** 2).sum(-1) < self.local_radius**2
        cand = gidx[rb] * T + rt[:, None]  # [R, n] flat agent-step index of candidate j
        nbr, deg = ell_from_mask(m, cand)
        rows = (ra + a0) * T + rt
        return rows, nbr, deg

    def forward(self, batch: Batch) -> Tensor:
        """Returns ``[A, T, D]`` per-step embeddings (rows of invalid steps are unspecified) and the
        valid mask is ``batch.obs_valid``."""
        A, T, D = batch.num_agents, batch.num_observed, self.embed_dim
        if T != self.historical_steps:
            raise ValueError(f"batch has {T} observed steps, the model was built for {self.historical_steps}")
        cos, sin = _rot_mats(batch.theta)  # [A]
        # per agent-step tables: [x, p] (scene frame) for neighbour rows
        table = torch.cat([batch.x, batch.positions], dim=-1).reshape(A * T, 4)
        ws = self.nbr_embed.fused_weights()
        edge_norm = self.nbr_embed.aggr_embed[3]

        cost = [T * int(c) ** 2 for c in (batch.agent_ptr[1:] - batch.agent_ptr[:-1]).tolist()]
        outs, all_rows = [], []
        for b0, b1 in scene_groups(cost, self.mask_budget):
            rows, nbr, deg = self.neighbours(batch, b0, b1)
            if rows.numel() == 0:
                continue
            ra = torch.div(rows, T, rounding_mode="floor")
            rt = rows - ra * T
            c, s = cos[ra], sin[ra]
            xi = table[rows]  # [R, 4]
            # centre embedding: own displacement in own frame, BOS token at the start of a run
            xr = torch.stack([c * xi[:, 0] + s * xi[:, 1], -s * xi[:, 0] + c * xi[:, 1]], dim=-1)
            z = self.center_embed(xr)
            bos = batch.bos_mask.reshape(-1)[rows]
            z = torch.where(bos[:, None], self.bos_token[rt], z)
            zn = self.norm1(z)
            qk = self.edge_queries(zn, edge_norm)  # [R, H, D]
            M, off = edge_input_maps(c, s, xi[:, 2:])
            aes, asums = [], []
            for s0, s1, dm in row_chunks(deg, self.chunk_edges):
                if dm == 0:
                    aes.append(zn.new_zeros(s1 - s0, self.num_heads, D))
                    asums.append(zn.new_zeros(s1 - s0, self.num_heads))
                    continue
                idx = nbr[s0:s1, :dm]
                u = torch.baddbmm(off[s0:s1], table[idx], M[s0:s1])  # [Rc, dm, 6]
                y, rstd = self.nbr_embed.fused(u.view(-1, 6), output="centred", weights=ws, augmented=True)
                ae, asum = self.attend(y.view(s1 - s0, dm, D), rstd.view(s1 - s0, dm), deg[s0:s1], qk[s0:s1])
                aes.append(ae)
                asums.append(asum)
            msg = self.edge_values(torch.cat(aes), torch.cat(asums), edge_norm)
            outs.append(self.gated_update(z, zn, msg))
            all_rows.append(rows)
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        rows = all_rows[0] if len(all_rows) == 1 else torch.cat(all_rows)
        if rows.shape[0] == A * T:  # every agent valid at every step: rows are 0..A*T-1 in order
            return out.view(A, T, D)
        full = out.new_zeros(A * T, D)
        full = full.index_copy(0, rows, out)
        return full.view(A, T, D)


# ------------------------------------------------------------------------------------------------
# (b) temporal transformer
# ------------------------------------------------------------------------------------------------
class TemporalEncoderLayer(nn.Module):
    """Pre-LayerNorm transformer layer (causal self-attention + 4x ReLU MLP), batch-first."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.in_proj = nn.Linear(embed_dim, 3 * embed_dim)
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.attn_drop = nn.Dropout(dropout)
        self.linear1 = nn.Linear(embed_dim, embed_dim * 4)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(embed_dim * 4, embed_dim)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def _ff(self, x: Tensor) -> Tensor:
        return self.dropout2(self.linear2(self.dropout(F.relu(self.linear1(x)))))

    def forward(self, x: Tensor, last_only: bool = False) -> Tensor:
        """``x [A, S, D]`` -> ``[A, S, D]``, or ``[A, D]`` for the last token only when
        ``last_only`` (the last token attends to all, so only its query is evaluated)."""
        A, S, D = x.shape
        H = self.num_heads
        d = D // H
        p = self.attn_drop.p if self.attn_drop.training else 0.0
        h = self.norm1(x)
        if not last_only:
            qkv = self.in_proj(h).view(A, S, 3, H, d).permute(2, 0, 3, 1, 4)  # [3, A, H, S, d]
            a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], dropout_p=p, is_causal=True)
            x = x + self.dropout1(self.out_proj(a.transpose(1, 2).reshape(A, S, D)))
            return x + self._ff(self.norm2(x))
        w, b = self.in_proj.weight, self.in_proj.bias
        q = F.linear(h[:, -1], w[:D], b[:D]).view(A, H, 1, d)
        kv = F.linear(h, w[D:], b[D:]).view(A, S, 2, H, d).permute(2, 0, 3, 1, 4)  # [2, A, H, S, d]
        a = F.scaled_dot_product_attention(q, kv[0], kv[1], dropout_p=p)  # [A, H, 1, d]
        y = x[:, -1] + self.dropout1(self.out_proj(a.reshape(A, D)))
        return y + self._ff(self.norm2(y))


class TemporalEncoder(nn.Module):
    """Transformer over each agent's per-step embeddings: learnable padding token at invalid steps,
    CLS token appended, learnable positional embeddings, causal mask; output = CLS ``[A, D]``."""

    def __init__(
        self, historical_steps: int, embed_dim: int, num_heads: int = 8, num_layers: int = 4, dropout: float = 0.1
    ) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.layers = nn.ModuleList([TemporalEncoderLayer(embed_dim, num_heads, dropout) for _ in range(num_layers)])
        self.norm = nn.LayerNorm(embed_dim)
        self.padding_token = nn.Parameter(torch.empty(historical_steps, embed_dim))
        self.cls_token = nn.Parameter(torch.empty(1, embed_dim))
        self.pos_embed = nn.Parameter(torch.empty(historical_steps + 1, embed_dim))
        self.apply(init_weights)
        for p in (self.padding_token, self.cls_token, self.pos_embed):
            nn.init.normal_(p, mean=0.0, std=0.02)

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        """``x [A, T, D]``, ``valid [A, T]`` -> ``[A, D]``."""
        A = x.shape[0]
        x = torch.where(valid[..., None], x, self.padding_token)
        x = torch.cat([x, self.cls_token.expand(A, 1, -1)], dim=1) + self.pos_embed
        for i, layer in enumerate(self.layers):
            x = layer(x, last_only=i == len(self.layers) - 1)
        if x.dim() == 3:  # no layers
            x = x[:, -1]
        return self.norm(x)


# ------------------------------------------------------------------------------------------------
# (c) agent-lane attention
# ------------------------------------------------------------------------------------------------
class ALEncoder(GatedEdgeAttention):
    """Attention of each agent (present at the last observed step) to the lane vectors whose start
    is within ``local_radius`` of it. Edge = [lane vector, lane start - agent position] rotated into
    the agent's frame, plus is_intersection / turn direction / lane type embeddings."""

    def __init__(
        self,
        embed_dim: int,
        num_heads: int = 8,
        dropout: float = 0.1,
        local_radius: float | None = 50.0,
        chunk_edges: int = DEFAULT_CHUNK_EDGES,
        mask_budget: int = DEFAULT_MASK_BUDGET,
    ) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.local_radius = local_radius
        self.chunk_edges = chunk_edges
        self.mask_budget = mask_budget
        self.lane_embed = MultipleInputEmbedding([2, 2], embed_dim)
        self.is_intersection_embed = nn.Parameter(torch.empty(2, embed_dim))
        self.turn_direction_embed = nn.Parameter(torch.empty(NUM_TURN_DIRECTIONS, embed_dim))
        self.lane_type_embed = nn.Parameter(torch.empty(len(LaneType), embed_dim))
        self.apply(init_weights)
        for p in (self.is_intersection_embed, self.turn_direction_embed, self.lane_type_embed):
            nn.init.normal_(p, mean=0.0, std=0.02)

    def neighbours(self, batch: Batch, b0: int, b1: int) -> tuple[Tensor, Tensor]:
        """Lane neighbour lists of the agents of scenes b0..b1-1 (all agents are rows; agents not
        present at the last observed step get none). Returns nbr ``[A_g, Dmax]`` (global lane
        index), deg ``[A_g]``."""
        ptr, lptr = batch.agent_ptr, batch.lane_ptr
        a0, a1 = int(ptr[b0]), int(ptr[b1])
        l0, l1 = int(lptr[b0]), int(lptr[b1])
        dev = batch.x.device
        nl = int((lptr[b0 + 1 : b1 + 1] - lptr[b0:b1]).max())
        if nl == 0:
            return torch.zeros(a1 - a0, 0, dtype=torch.long, device=dev), torch.zeros(
                a1 - a0, dtype=torch.long, device=dev
            )
        nb = b1 - b0
        lb = batch.lane_batch[l0:l1] - b0
        ls = batch.lane_slot[l0:l1]
        LP = batch.lane_positions.new_full((nb, nl, 2), float("inf"))
        LP[lb, ls] = batch.lane_positions[l0:l1]
        gl = torch.zeros(nb, nl, dtype=torch.long, device=dev)
        gl[lb, ls] = torch.arange(l0, l1, device=dev)
        bl = batch.batch[a0:a1] - b0
        pa = batch.positions[a0:a1, -1]  # [Ag, 2]
        d2 = ((LP[bl] - pa[:, None, :]) ** 2).sum(-1)  # [Ag, nl]  (inf for padding)
        m = torch.isfinite(d2) & batch.obs_valid[a0:a1, -1:]
        if self.local_radius is not None:
            m &= d2 < self.local_radius**2
        return ell_from_mask(m, gl[bl])

    def forward(self, batch: Batch, x: Tensor) -> Tensor:
        """``x [A, D]`` temporal embeddings -> ``[A, D]``."""
        D = self.embed_dim
        xn = self.norm1(x)
        edge_norm = self.lane_embed.aggr_embed[3]
        if batch.num_lanes == 0:
            msg = xn.new_zeros(x.shape)
            return self.gated_update(x, xn, msg)
        ws = self.lane_embed.fused_weights()
        cos, sin = _rot_mats(batch.theta)
        qk = self.edge_queries(xn, edge_norm)
        M, off = edge_input_maps(cos, sin, batch.positions[:, -1])
        table = torch.cat([batch.lane_vectors, batch.lane_positions], dim=-1)  # [L, 4]
        cat_table = (
            self.is_intersection_embed[batch.lane_is_intersection.clamp(0, 1)]
            + self.turn_direction_embed[batch.lane_turn.clamp(0, NUM_TURN_DIRECTIONS - 1)]
            + self.lane_type_embed[batch.lane_type.clamp(0, len(LaneType) - 1)]
            + ws.b2
        )  # [L, D], includes the second-Linear bias
        ws_nob = dataclasses.replace(ws, b2=torch.zeros_like(ws.b2))
        cost = [
            int(a) * int(lc)
            for a, lc in zip(
                (batch.agent_ptr[1:] - batch.agent_ptr[:-1]).tolist(), (batch.lane_ptr[1:] - batch.lane_ptr[:-1]).tolist()
            )
        ]
        aes, asums = [], []
        for b0, b1 in scene_groups(cost, self.mask_budget):
            a0 = int(batch.agent_ptr[b0])
            nbr, deg = self.neighbours(batch, b0, b1)
            for s0, s1, dm in row_chunks(deg, self.chunk_edges):
                if dm == 0:
                    aes.append(xn.new_zeros(s1 - s0, self.num_heads, D))
                    asums.append(xn.new_zeros(s1 - s0, self.num_heads))
                    continue
                r0, r1 = a0 + s0, a0 + s1
                idx = nbr[s0:s1, :dm]
                u = torch.baddbmm(off[r0:r1], table[idx], M[r0:r1])  # [Rc, dm, 6]
                y, rstd = self.lane_embed.fused(
                    u.view(-1, 6), categorical=cat_table[idx.reshape(-1)], output="centred", weights=ws_nob,
                    augmented=True,
                )
                ae, asum = self.attend(y.view(s1 - s0, dm, D), rstd.view(s1 - s0, dm), deg[s0:s1], qk[r0:r1])
                aes.append(ae)
                asums.append(asum)
        ae = torch.cat(aes) if aes else xn.new_zeros(x.shape[0], self.num_heads, D)
        asum = torch.cat(asums) if asums else xn.new_zeros(x.shape[0], self.num_heads)
        msg = self.edge_values(ae, asum, edge_norm)
        return self.gated_update(x, xn, msg)


# ------------------------------------------------------------------------------------------------
class LocalEncoder(nn.Module):
    """(a) agent-agent attention per step -> (b) temporal transformer -> (c) agent-lane attention.

    ``forward(batch) -> [A, D]`` local embeddings.
    """

    def __init__(
        self,
        historical_steps: int,
        embed_dim: int,
        num_heads: int = 8,
        dropout: float = 0.1,
        num_temporal_layers: int = 4,
        local_radius: float | None = 50.0,
        chunk_edges: int = DEFAULT_CHUNK_EDGES,
    ) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.aa_encoder = AAEncoder(
            historical_steps, embed_dim, num_heads, dropout, local_radius, chunk_edges=chunk_edges
        )
        self.temporal_encoder = TemporalEncoder(historical_steps, embed_dim, num_heads, num_temporal_layers, dropout)
        self.al_encoder = ALEncoder(embed_dim, num_heads, dropout, local_radius, chunk_edges=chunk_edges)

    def forward(self, batch: Batch) -> Tensor:
        out = self.aa_encoder(batch)  # [A, T, D]
        out = self.temporal_encoder(out, batch.obs_valid)  # [A, D]
        return self.al_encoder(batch, out)
