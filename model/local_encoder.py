"""HiVT local encoder: agent-agent attention at every observed step, temporal transformer,
agent-lane attention (ZikangZhou/HiVT, models/local_encoder.py; REFERENCE 2).

The official code loops over the observed steps in Python and runs one PyTorch-Geometric message
passing per step. Here all steps of all scenes of a batch go through the same few tensor ops:

* Neighbour lists come from dense, per-scene padded masks (``[scenes, T, N, N]`` for agent-agent,
  ``[agents, lanes]`` for agent-lane; a batch is split into scene groups to bound their size) and
  are stored as "ELL" rows sorted by decreasing degree, processed in chunks of about
  ``chunk_edges`` neighbour slots (``model.attention``: ``ell_from_mask``, ``row_chunks``).
  (Index-based scatter-softmax over an edge list was the alternative; its gathers of 64-wide rows
  and scatter-adds cost more than the padded dense softmax over sorted rows.)
* Attention is *factorised* (``model.attention.GatedEdgeAttention``): no per-edge key or value
  projection is computed, and the edge embedding's final LayerNorm folds into the same formulas.
* The edge embedding runs on the fused path of ``MultipleInputEmbedding`` (closed-form LayerNorm of
  the 2-d branches, one GEMM for both branches' second Linears, oneDNN GEMMs with fused bias/ReLU).
* The temporal transformer's last layer only evaluates the CLS query (with the causal mask nothing
  else reaches the output).

It is the same function as HiVT's, checked against a literal edge-list re-implementation in
tests/model/test_backbone.py.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.attention import DEFAULT_CHUNK_EDGES, GatedEdgeAttention, ell_from_mask, scene_groups
from model.dropout_attention import dropout_attention
from model.embedding import Dropout, MultipleInputEmbedding, SingleInputEmbedding, init_weights, linear
from model.features import NUM_TURN_DIRECTIONS, Batch
from storage.scenario import LaneType

DEFAULT_MASK_BUDGET = 1 << 22  # dense (receiver, candidate) pairs per scene group for masks


# ------------------------------------------------------------------------------------------------
# edge geometry
# ------------------------------------------------------------------------------------------------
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


def edge_inputs(table: Tensor, idx: Tensor, M: Tensor, off: Tensor, r0: int, r1: int) -> Tensor:
    """Fused embedding inputs ``[(r1 - r0) * dm, 6]`` of receivers r0..r1-1 and their neighbour
    slots ``idx [r1 - r0, dm]`` (rows ``[v, p]`` of ``table``), through the maps of
    :func:`edge_input_maps`."""
    nb = table.index_select(0, idx.reshape(-1)).view(r1 - r0, idx.shape[1], 4)
    return torch.baddbmm(off[r0:r1], nb, M[r0:r1]).view(-1, 6)  # [rc, dm, 6] -> [rc * dm, 6]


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
        super().__init__(embed_dim, num_heads, dropout, chunk_edges)
        self.historical_steps = historical_steps
        self.local_radius = local_radius
        self.mask_budget = mask_budget
        self.center_embed = SingleInputEmbedding(2, embed_dim)
        self.nbr_embed = MultipleInputEmbedding([2, 2], embed_dim)
        self.bos_token = nn.Parameter(torch.empty(historical_steps, embed_dim))
        self.apply(init_weights)
        nn.init.normal_(self.bos_token, mean=0.0, std=0.02)

    def neighbours(self, batch: Batch, b0: int, b1: int) -> tuple[Tensor, Tensor, Tensor]:
        """Receivers and neighbour lists of scenes b0..b1-1, sorted by decreasing degree.

        Returns rows ``[R_g]`` (flat agent-step index a*T + t of each valid receiver), nbr
        ``[R_g, Dmax]`` (flat agent-step index of each neighbour at the same step), deg ``[R_g]``.
        """
        T = batch.num_observed
        ptr = batch.agent_ptr
        a0, a1 = int(ptr[b0]), int(ptr[b1])
        n = int((ptr[b0 + 1 : b1 + 1] - ptr[b0:b1]).max())
        nb = b1 - b0
        dev = batch.x.device
        pad = (batch.batch[a0:a1] - b0) * n + batch.agent_slot[a0:a1]  # padded slot of each agent
        P = batch.positions.new_zeros(nb * n, T, 2).index_copy_(0, pad, batch.positions[a0:a1])
        V = torch.zeros(nb * n, T, dtype=torch.bool, device=dev).index_copy_(0, pad, batch.obs_valid[a0:a1])
        P = P.view(nb, n, T, 2).transpose(1, 2).contiguous()  # [nb, T, n, 2]
        V = V.view(nb, n, T).transpose(1, 2).contiguous()  # [nb, T, n]
        m = V[..., :, None] & V[..., None, :]  # [nb, T, i, j]
        m &= ~torch.eye(n, dtype=torch.bool, device=dev)
        if self.local_radius is not None:
            px, py = P[..., 0], P[..., 1]
            dx = px[..., None, :] - px[..., :, None]
            dy = py[..., None, :] - py[..., :, None]
            m &= dx.mul_(dx).add_(dy.mul_(dy)) < self.local_radius**2
        q = V.reshape(-1).nonzero().squeeze(1)  # valid receivers, flat (b, t, i)
        order, slots, deg = ell_from_mask(m.view(-1, n).index_select(0, q))
        q = q.index_select(0, order)
        bt = torch.div(q, n, rounding_mode="floor")
        i = q - bt * n
        bl = torch.div(bt, T, rounding_mode="floor")
        t = bt - bl * T
        first = ptr[b0:b1].index_select(0, bl)  # first agent of the receiver's scene
        rows = (first + i) * T + t
        nbr = (first * T + t)[:, None] + slots * T
        return rows, nbr, deg

    def forward(self, batch: Batch) -> Tensor:
        """Returns ``[A, T, D]`` per-step embeddings (rows of invalid steps are 0; the temporal
        encoder replaces them by its padding token)."""
        A, T, D = batch.num_agents, batch.num_observed, self.embed_dim
        if T != self.historical_steps:
            raise ValueError(f"batch has {T} observed steps, the model was built for {self.historical_steps}")
        cos, sin = _rot_mats(batch.theta)  # [A]
        # per agent-step table: [x, p] (scene frame), for receivers and neighbours
        table = torch.cat([batch.x, batch.positions], dim=-1).reshape(A * T, 4)
        ws = self.nbr_embed.fused_weights()
        aw = self.attention_weights(self.nbr_embed.aggr_embed[3])

        cost = [T * int(c) ** 2 for c in (batch.agent_ptr[1:] - batch.agent_ptr[:-1]).tolist()]
        outs, all_rows = [], []
        for b0, b1 in scene_groups(cost, self.mask_budget):
            rows, nbr, deg = self.neighbours(batch, b0, b1)
            if rows.numel() == 0:
                continue
            ra = torch.div(rows, T, rounding_mode="floor")
            rt = rows - ra * T
            c, s = cos.index_select(0, ra), sin.index_select(0, ra)
            xi = table.index_select(0, rows)  # [R, 4]
            # centre embedding: own displacement in own frame, BOS token at the start of a run
            xr = torch.stack([c * xi[:, 0] + s * xi[:, 1], -s * xi[:, 0] + c * xi[:, 1]], dim=-1)
            z = self.center_embed(xr)
            bos = batch.bos_mask.reshape(-1).index_select(0, rows)
            z = torch.where(bos[:, None], self.bos_token.index_select(0, rt), z)
            zn = self.norm1(z)
            M, off = edge_input_maps(c, s, xi[:, 2:])

            def edge_fn(
                r0: int, r1: int, idx: Tensor, off: Tensor = off, M: Tensor = M
            ) -> tuple[Tensor, Tensor]:
                u = edge_inputs(table, idx, M, off, r0, r1)
                y, rstd = self.nbr_embed.fused(u, output="centred", weights=ws, augmented=True)
                return y.view(r1 - r0, idx.shape[1], D), rstd.view(r1 - r0, idx.shape[1])

            msg = self.aggregate(zn, nbr, deg, edge_fn, aw)
            outs.append(self.gated_update(z, zn, msg))
            all_rows.append(rows)
        if not outs:
            return table.new_zeros(A, T, D)
        out = outs[0] if len(outs) == 1 else torch.cat(outs)
        rows = all_rows[0] if len(all_rows) == 1 else torch.cat(all_rows)
        return out.new_zeros(A * T, D).index_copy(0, rows, out).view(A, T, D)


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
        self.attn_drop = Dropout(dropout)
        self.linear1 = nn.Linear(embed_dim, embed_dim * 4)
        self.dropout = Dropout(dropout)
        self.linear2 = nn.Linear(embed_dim * 4, embed_dim)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.dropout1 = Dropout(dropout)
        self.dropout2 = Dropout(dropout)

    def _ff(self, x: Tensor) -> Tensor:
        shape = x.shape
        h = self.dropout(linear(x.reshape(-1, shape[-1]), self.linear1.weight, self.linear1.bias, relu=True))
        return self.dropout2(linear(h, self.linear2.weight, self.linear2.bias)).view(shape)

    def _attention(self, q: Tensor, k: Tensor, v: Tensor, causal: bool) -> Tensor:
        """``q [A, H, Sq, d]``, ``k, v [A, H, S, d]`` -> ``[A, H, Sq, d]``. With dropout (training)
        one autograd node (``model.dropout_attention``; PyTorch's fused CPU kernel has no dropout);
        without, PyTorch's fused kernel for long sequences, batched matmuls for short ones."""
        S = k.shape[2]
        dropping = self.attn_drop.training and self.attn_drop.p > 0
        if dropping and self.attn_drop.p < 1:
            return dropout_attention(q, k, v, causal, self.attn_drop)
        if S > 32 and not dropping:
            return F.scaled_dot_product_attention(q, k, v, is_causal=causal)
        Sq, d = q.shape[2], q.shape[3]
        s = torch.matmul(q, k.transpose(-1, -2)) * (d**-0.5)  # [A, H, Sq, S]
        if causal:
            s = s + torch.full((Sq, S), float("-inf"), device=s.device, dtype=s.dtype).triu_(1)
        return torch.matmul(self.attn_drop(torch.softmax(s, dim=-1)), v)

    def forward(self, x: Tensor, last_only: bool = False) -> Tensor:
        """``x [A, S, D]`` -> ``[A, S, D]``, or ``[A, D]`` for the last token only when
        ``last_only`` (the last token attends to all, so only its query is evaluated)."""
        A, S, D = x.shape
        H = self.num_heads
        d = D // H
        h = self.norm1(x).view(A * S, D)
        w, b = self.in_proj.weight, self.in_proj.bias
        if not last_only:
            qkv = linear(h, w, b).view(A, S, 3, H, d).permute(2, 0, 3, 1, 4)  # [3, A, H, S, d]
            a = self._attention(qkv[0], qkv[1], qkv[2], causal=True)
            a = linear(a.transpose(1, 2).reshape(A * S, D), self.out_proj.weight, self.out_proj.bias)
            x = x + self.dropout1(a.view(A, S, D))
            return x + self._ff(self.norm2(x))
        q = linear(h.view(A, S, D)[:, -1], w[:D], b[:D]).view(A, H, 1, d)
        kv = linear(h, w[D:], b[D:]).view(A, S, 2, H, d).permute(2, 0, 3, 1, 4)  # [2, A, H, S, d]
        a = self._attention(q, kv[0], kv[1], causal=False)  # [A, H, 1, d]
        y = x[:, -1] + self.dropout1(linear(a.reshape(A, D), self.out_proj.weight, self.out_proj.bias))
        return y + self._ff(self.norm2(y))


class TemporalEncoder(nn.Module):
    """Transformer over each agent's per-step embeddings: learnable padding token at invalid steps,
    CLS token appended, learnable positional embeddings, causal mask; output = CLS ``[A, D]``."""

    def __init__(
        self,
        historical_steps: int,
        embed_dim: int,
        num_heads: int = 8,
        num_layers: int = 4,
        dropout: float = 0.1,
        chunk_tokens: int = 4096,
    ) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.chunk_tokens = chunk_tokens
        self.layers = nn.ModuleList(
            [TemporalEncoderLayer(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.padding_token = nn.Parameter(torch.empty(historical_steps, embed_dim))
        self.cls_token = nn.Parameter(torch.empty(1, embed_dim))
        self.pos_embed = nn.Parameter(torch.empty(historical_steps + 1, embed_dim))
        self.apply(init_weights)
        for p in (self.padding_token, self.cls_token, self.pos_embed):
            nn.init.normal_(p, mean=0.0, std=0.02)

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        """``x [A, T, D]``, ``valid [A, T]`` -> ``[A, D]``. Agents are processed in chunks of about
        ``chunk_tokens`` tokens so that the per-token activations stay in cache."""
        A, T = x.shape[:2]
        step = max(1, self.chunk_tokens // (T + 1))
        outs = []
        for a0 in range(0, A, step):
            a1 = min(A, a0 + step)
            h = torch.where(valid[a0:a1, :, None], x[a0:a1], self.padding_token)
            h = torch.cat([h, self.cls_token.expand(a1 - a0, 1, -1)], dim=1) + self.pos_embed
            for i, layer in enumerate(self.layers):
                h = layer(h, last_only=i == len(self.layers) - 1)
            outs.append(h[:, -1] if h.dim() == 3 else h)  # 3-dim only without layers
        out = torch.cat(outs) if len(outs) > 1 else outs[0]
        return self.norm(out)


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
        super().__init__(embed_dim, num_heads, dropout, chunk_edges)
        self.local_radius = local_radius
        self.mask_budget = mask_budget
        self.lane_embed = MultipleInputEmbedding([2, 2], embed_dim)
        self.is_intersection_embed = nn.Parameter(torch.empty(2, embed_dim))
        self.turn_direction_embed = nn.Parameter(torch.empty(NUM_TURN_DIRECTIONS, embed_dim))
        self.lane_type_embed = nn.Parameter(torch.empty(len(LaneType), embed_dim))
        self.apply(init_weights)
        for p in (self.is_intersection_embed, self.turn_direction_embed, self.lane_type_embed):
            nn.init.normal_(p, mean=0.0, std=0.02)

    def neighbours(self, batch: Batch, b0: int, b1: int) -> tuple[Tensor, Tensor, Tensor]:
        """Lane neighbour lists of the agents of scenes b0..b1-1 (every agent is a row; agents not
        present at the last observed step get none), sorted by decreasing degree.

        Returns rows ``[A_g]`` (agent index), nbr ``[A_g, Dmax]`` (lane index), deg ``[A_g]``.
        """
        ptr, lptr = batch.agent_ptr, batch.lane_ptr
        a0, a1 = int(ptr[b0]), int(ptr[b1])
        l0, l1 = int(lptr[b0]), int(lptr[b1])
        nl = int((lptr[b0 + 1 : b1 + 1] - lptr[b0:b1]).max())
        nb = b1 - b0
        bl = batch.batch[a0:a1] - b0
        LP = batch.lane_positions.new_full((nb * nl, 2), float("inf"))
        if l1 > l0:
            LP.index_copy_(
                0, (batch.lane_batch[l0:l1] - b0) * nl + batch.lane_slot[l0:l1], batch.lane_positions[l0:l1]
            )
        pa = batch.positions[a0:a1, -1]  # [Ag, 2]
        d = LP.view(nb, nl, 2).index_select(0, bl) - pa[:, None, :]  # [Ag, nl, 2] (inf for padding)
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1]
        m = torch.isfinite(d2) & batch.obs_valid[a0:a1, -1:]
        if self.local_radius is not None:
            m &= d2 < self.local_radius**2
        order, slots, deg = ell_from_mask(m)
        nbr = (slots + lptr[b0:b1].index_select(0, bl.index_select(0, order))[:, None]).clamp_(
            max=max(l1 - 1, 0)
        )
        return order + a0, nbr, deg

    def forward(self, batch: Batch, x: Tensor) -> Tensor:
        """``x [A, D]`` temporal embeddings -> ``[A, D]``."""
        A, D = x.shape
        xn = self.norm1(x)
        if batch.num_lanes == 0:
            return self.gated_update(x, xn, xn.new_zeros(x.shape))
        ws = self.lane_embed.fused_weights()
        aw = self.attention_weights(self.lane_embed.aggr_embed[3])
        cos, sin = _rot_mats(batch.theta)
        table = torch.cat([batch.lane_vectors, batch.lane_positions], dim=-1)  # [L, 4]
        cat_table = (
            self.is_intersection_embed[batch.lane_is_intersection.clamp(0, 1)]
            + self.turn_direction_embed[batch.lane_turn.clamp(0, NUM_TURN_DIRECTIONS - 1)]
            + self.lane_type_embed[batch.lane_type.clamp(0, len(LaneType) - 1)]
        )  # [L, D]
        sizes = (batch.agent_ptr[1:] - batch.agent_ptr[:-1]).tolist()
        lsizes = (batch.lane_ptr[1:] - batch.lane_ptr[:-1]).tolist()
        msgs, all_rows = [], []
        for b0, b1 in scene_groups([int(a) * int(lc) for a, lc in zip(sizes, lsizes)], self.mask_budget):
            rows, nbr, deg = self.neighbours(batch, b0, b1)
            M, off = edge_input_maps(
                cos.index_select(0, rows),
                sin.index_select(0, rows),
                batch.positions[:, -1].index_select(0, rows),
            )

            def edge_fn(
                r0: int, r1: int, idx: Tensor, off: Tensor = off, M: Tensor = M
            ) -> tuple[Tensor, Tensor]:
                e = self.lane_embed.fused(
                    edge_inputs(table, idx, M, off, r0, r1),
                    categorical=cat_table.index_select(0, idx.reshape(-1)),
                    output="centred",
                    weights=ws,
                    augmented=True,
                )
                return e[0].view(r1 - r0, idx.shape[1], D), e[1].view(r1 - r0, idx.shape[1])

            msgs.append(self.aggregate(xn.index_select(0, rows), nbr, deg, edge_fn, aw))
            all_rows.append(rows)
        msg = torch.cat(msgs) if len(msgs) > 1 else msgs[0]
        rows = torch.cat(all_rows) if len(all_rows) > 1 else all_rows[0]
        msg = msg.new_zeros(A, D).index_copy(0, rows, msg)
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
        self.temporal_encoder = TemporalEncoder(
            historical_steps, embed_dim, num_heads, num_temporal_layers, dropout
        )
        self.al_encoder = ALEncoder(embed_dim, num_heads, dropout, local_radius, chunk_edges=chunk_edges)

    def forward(self, batch: Batch) -> Tensor:
        out = self.aa_encoder(batch)  # [A, T, D]
        out = self.temporal_encoder(out, batch.obs_valid)  # [A, D]
        return self.al_encoder(batch, out)
