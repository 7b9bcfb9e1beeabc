"""Attention building blocks shared by HiVT's local encoder and global interactor (REFERENCE 2).

Both encoders use HiVT's attention block with edge-conditioned keys/values and a gated update:

    m  = sum_j softmax_j(q_i . k_ij) v_ij                      (k, v from the edge embedding)
    z' = m + sigmoid(W_ih m + W_hh z) * (W_self z - m)         (z = LayerNorm'd receiver)
    x  = x + Dropout(W_out z');  x = x + MLP(LayerNorm(x))     (4x MLP)

This module holds what they share:

* :class:`GatedAttention` - the layers of that block (the encoder's own projections, then the gated
  update and MLP) and :meth:`GatedAttention.gated_update`.
* Factorised edge attention, so that no per-edge key or value projection is computed:
  ``q_h . (W_k e + b_k) = (W_k,h^T q_h) . e + const`` (the constant cancels in the softmax) and
  ``sum_j a_j (W_v e_j + b_v) = W_v (sum_j a_j e_j) + b_v sum_j a_j``. Per edge this leaves a
  ``[H] x [D]`` score product and a weighted sum instead of two ``D x D`` projections (-40% FLOPs);
  the edge embedding's final LayerNorm folds into the same formulas (``fused(output="centred")``).
  :func:`factorised_queries` / :func:`factorised_values` (dense, the global interactor) and
  :class:`GatedEdgeAttention` (over neighbour lists, the local encoder).
* Neighbour lists and chunking: :func:`ell_from_mask` stores them as "ELL" rows sorted by decreasing
  degree (receiver r has ``deg[r]`` neighbours in ``nbr[r, :deg[r]]``), :func:`row_chunks` cuts
  them into chunks of about ``chunk_edges`` neighbour slots (so that the per-edge tensors stay in
  cache and padding is negligible), :func:`scene_groups` bounds the size of dense per-scene masks.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import torch
from torch import Tensor, nn

from model.embedding import Dropout, linear

DEFAULT_CHUNK_EDGES = 8192  # edge slots per chunk of the edge pipeline (2 MiB per [E, 64] tensor)


# ------------------------------------------------------------------------------------------------
# neighbour lists and chunking
# ------------------------------------------------------------------------------------------------
def ell_from_mask(mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Left-packed neighbour lists from a dense receiver x candidate mask, rows sorted by
    decreasing degree.

    Args:
        mask: bool ``[R, C]``, True where candidate c is a neighbour of receiver r.
    Returns:
        order ``[R]`` (row r of the outputs is row ``order[r]`` of ``mask``), slots int64
        ``[R, Dmax]`` (candidate indices, ascending; unused slots hold 0, a valid candidate),
        deg int64 ``[R]`` (non-increasing).
    """
    R, C = mask.shape
    deg = mask.sum(dim=1)
    deg, order = torch.sort(deg, descending=True, stable=True)
    dmax = int(deg[0]) if R else 0
    if dmax == 0:
        return order, torch.zeros(R, 0, dtype=torch.long, device=mask.device), deg
    m = mask.index_select(0, order)
    pos = torch.cumsum(m, dim=1, dtype=torch.int32).sub_(1)
    pos = torch.where(m, pos, C).long()  # column C collects the non-neighbours
    slots = torch.zeros(R, C + 1, dtype=torch.long, device=mask.device)
    slots.scatter_(1, pos, torch.arange(C, device=mask.device).expand(R, C))
    return order, slots[:, :dmax], deg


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


def row_chunks(deg_sorted: list[int], chunk_edges: int) -> Iterator[tuple[int, int, int, int]]:
    """Chunks of rows sorted by decreasing degree: (start, end, max degree, min degree), each
    holding about ``chunk_edges`` neighbour slots (at least one row)."""
    R = len(deg_sorted)
    s = 0
    while s < R:
        dm = deg_sorted[s]
        e = min(R, s + max(1, chunk_edges // max(dm, 1)))
        yield s, e, dm, deg_sorted[e - 1]
        s = e


# ------------------------------------------------------------------------------------------------
# factorised edge keys / values (dense form)
# ------------------------------------------------------------------------------------------------
def factorised_queries(q: Tensor, lin_k: nn.Linear, edge_norm: nn.LayerNorm) -> Tensor:
    """Per-head keys folded into the queries: ``q [R, H, d]`` -> ``[R, H, D]`` with
    ``qk[r, h] = edge_norm.weight * (W_k,h^T q[r, h]) / sqrt(d)``, so that the score against an edge
    embedding ``e = g * n + beta`` is ``qk . n`` up to a per-(r, h) constant (which, like the key
    bias, cancels in the softmax)."""
    _, H, d = q.shape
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
# the block's layers and its gated update
# ------------------------------------------------------------------------------------------------
class GatedAttention(nn.Module):
    """The layers of HiVT's attention block (see the module docstring).

    A subclass names its query/key/value projections in ``projections``: each is an
    ``nn.Linear(D, D)`` attribute of that name, registered first and in that order, then come
    ``lin_self, attn_drop, lin_ih, lin_hh, out_proj, proj_drop, norm1, norm2, mlp``. The order is
    that of HiVT's modules and fixes the state-dict keys and the parameter initialisation (the
    encoders run ``init_weights`` over their modules in registration order).
    """

    projections: tuple[str, ...] = ()

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        for name in self.projections:
            setattr(self, name, nn.Linear(embed_dim, embed_dim))
        self.lin_self = nn.Linear(embed_dim, embed_dim)
        self.attn_drop = Dropout(dropout)
        self.lin_ih = nn.Linear(embed_dim, embed_dim)
        self.lin_hh = nn.Linear(embed_dim, embed_dim)
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        self.proj_drop = Dropout(dropout)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.mlp = nn.Sequential(
            nn.Linear(embed_dim, embed_dim * 4),
            nn.ReLU(inplace=True),
            Dropout(dropout),
            nn.Linear(embed_dim * 4, embed_dim),
            Dropout(dropout),
        )

    def gated_update(self, x: Tensor, zn: Tensor, m: Tensor) -> Tensor:
        """HiVT's update of ``x`` (``zn = norm1(x)``, ``m`` aggregated messages; all ``[R, D]``):
        ``z = m + sigmoid(W_ih m + W_hh zn) * (W_self zn - m)``, ``x + drop(W_out z)``, then
        ``+ MLP(norm2(.))``."""
        lin_ih, lin_hh, lin_self, out_proj = self.lin_ih, self.lin_hh, self.lin_self, self.out_proj
        gate = torch.sigmoid(linear(m, lin_ih.weight, lin_ih.bias) + linear(zn, lin_hh.weight, lin_hh.bias))
        z = m + gate * (linear(zn, lin_self.weight, lin_self.bias) - m)
        x = x + self.proj_drop(linear(z, out_proj.weight, out_proj.bias))
        fc1, drop1, fc2, drop2 = self.mlp[0], self.mlp[2], self.mlp[3], self.mlp[4]
        h = drop1(linear(self.norm2(x), fc1.weight, fc1.bias, relu=True))
        return x + drop2(linear(h, fc2.weight, fc2.bias))


# ------------------------------------------------------------------------------------------------
# edge attention over neighbour lists
# ------------------------------------------------------------------------------------------------
class GatedEdgeAttention(GatedAttention):
    """:class:`GatedAttention` whose keys and values come from the edge embedding alone
    (``lin_q`` on the receiver, ``lin_k``/``lin_v`` on the edge), evaluated in factorised form over
    neighbour lists (:meth:`aggregate`) in chunks of about ``chunk_edges`` neighbour slots."""

    projections = ("lin_q", "lin_k", "lin_v")

    def __init__(
        self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1, chunk_edges: int = DEFAULT_CHUNK_EDGES
    ) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.chunk_edges = chunk_edges

    def attention_weights(self, edge_norm: nn.LayerNorm) -> tuple[Tensor, Tensor, Tensor]:
        """Derived weights of :meth:`aggregate`, computed once per forward.

        ``wk [H, d, D]``: per head ``qk_h = q_h @ wk[h] = g * (W_k,h^T q_h) / sqrt(d)`` with
        ``q = lin_q(zn)`` and ``g`` the edge LayerNorm gain; the score against the normalised edge
        ``n`` is ``qk_h . n`` up to a per-(receiver, head) constant ``q_h . (W_k,h beta + b_k,h)``,
        which cancels in the softmax.
        ``wv [H, D, d]``, ``bv [H, H * d]``: ``msg_h = ae_h @ wv[h] + asum_h * bv[h]`` with
        ``ae_h = sum_j alpha_hj n_j`` and ``asum_h = sum_j alpha_hj`` equals
        ``sum_j alpha_hj (W_v,h e_j + b_v,h)`` for ``e = g n + beta``.
        """
        H, D = self.num_heads, self.embed_dim
        d = D // H
        g, beta = edge_norm.weight, edge_norm.bias
        wk = (self.lin_k.weight * (g / math.sqrt(d))).view(H, d, D)
        wv3 = self.lin_v.weight.view(H, d, D)
        wv = (wv3 * g).transpose(1, 2)  # [H, D, d]
        bv = torch.block_diag(*((wv3 @ beta) + self.lin_v.bias.view(H, d)).unbind(0))  # [H, H*d]
        return wk, wv, bv

    def aggregate(
        self,
        zn: Tensor,
        nbr: Tensor,
        deg: Tensor,
        edge_fn: Callable[[int, int, Tensor], tuple[Tensor, Tensor]],
        weights: tuple[Tensor, Tensor, Tensor],
    ) -> Tensor:
        """Attention messages of receivers over their neighbour lists.

        Args:
            zn: ``[R, D]`` normalised receivers, sorted by decreasing degree.
            nbr: ``[R, Dmax]`` neighbour lists (left-packed), ``deg [R]`` their lengths
                (non-increasing).
            edge_fn: ``(r0, r1, nbr[r0:r1, :dm]) -> (y [r1 - r0, dm, D], rstd [r1 - r0, dm])``,
                the edge embeddings of receivers r0..r1-1 and their first ``dm`` neighbour slots
                as centred vectors and inverse norms (normalised, un-scaled ``n = y * rstd``; see
                ``MultipleInputEmbedding.fused(output="centred")``).
            weights: :meth:`attention_weights`.
        Returns:
            ``[R, D]`` aggregated messages (0 for receivers without neighbours).
        """
        R, D = zn.shape
        H = self.num_heads
        d = D // H
        wk, wv, bv = weights
        if R == 0 or nbr.shape[1] == 0:
            return zn.new_zeros(R, D)
        deg_list = deg.tolist()
        msgs = []
        for s0, s1, dm, dmin in row_chunks(deg_list, self.chunk_edges):
            rc = s1 - s0
            if dm == 0:
                msgs.append(zn.new_zeros(rc, D))
                continue
            y, rstd = edge_fn(s0, s1, nbr[s0:s1, :dm])  # [rc, dm, D], [rc, dm]: n = y * rstd
            r = rstd[:, None, :]
            q = linear(zn[s0:s1], self.lin_q.weight, self.lin_q.bias).view(rc, H, d)
            qk = torch.bmm(q.transpose(0, 1), wk).transpose(0, 1)  # [rc, H, D]
            sc = torch.bmm(qk, y.transpose(1, 2)) * r  # [rc, H, dm]
            if dmin < dm:
                pad = torch.arange(dm, device=zn.device)[None, :] >= deg[s0:s1, None]
                sc = sc.masked_fill(pad[:, None, :], torch.finfo(sc.dtype).min)
            alpha = torch.softmax(sc, dim=-1)
            if dmin == 0:
                alpha = alpha * (deg[s0:s1] > 0).to(alpha.dtype)[:, None, None]
            alpha = self.attn_drop(alpha)
            ae = torch.bmm(alpha * r, y)  # [rc, H, D]
            m = torch.bmm(ae.transpose(0, 1), wv).transpose(0, 1).reshape(rc, D)  # [rc, H*d]
            msgs.append(torch.addmm(m, alpha.sum(dim=-1), bv))
        return torch.cat(msgs) if len(msgs) > 1 else msgs[0]
