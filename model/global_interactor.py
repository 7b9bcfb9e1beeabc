"""HiVT global interactor (ZikangZhou/HiVT, models/global_interactor.py; REFERENCE 2).

Attention among all agents of a scene that are present at the last observed step (no radius), for
``num_layers`` layers; edge = relative position rotated into the receiver's frame plus cos/sin of
the heading difference. Keys and values are node term + edge term:
``k_ij = W_kn x_j + W_ke e_ij``, ``v_ij = W_vn x_j + W_ve e_ij``. Then LayerNorm and one Linear to K
mode embeddings: ``[K, A, D]``.

Scenes are processed densely (padded to the largest scene of a group of scenes); the edge terms use
the same factorisation as the local encoder (no per-edge ``D x D`` projection; see
``model.attention``), the node terms are ordinary batched attention matmuls.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from model.attention import GatedAttention, factorised_queries, factorised_values, scene_groups
from model.embedding import MultipleInputEmbedding, init_weights
from model.features import Batch

DEFAULT_PAIR_BUDGET = 1 << 17  # (receiver, sender) pairs per scene group (edge tensor ~32 MiB at D=64)


class GlobalInteractorLayer(GatedAttention):
    """One pre-LayerNorm attention layer with node+edge keys/values and HiVT's gated update."""

    projections = ("lin_q_node", "lin_k_node", "lin_k_edge", "lin_v_node", "lin_v_edge")

    def forward(self, x: Tensor, e: Tensor, mask: Tensor, edge_norm: nn.LayerNorm) -> Tensor:
        """
        Args:
            x: ``[b, n, D]`` agent embeddings (padded scenes).
            e: ``[b, n, n, D]`` normalised, un-scaled edge embeddings (receiver i, sender j).
            mask: bool ``[b, n, n]`` valid (receiver, sender) pairs.
            edge_norm: the LayerNorm whose affine parameters ``e`` still lacks.
        Returns:
            ``[b, n, D]``.
        """
        b, n, D = x.shape
        H = self.num_heads
        d = D // H
        xn = self.norm1(x)
        q = self.lin_q_node(xn).view(b, n, H, d)
        k = self.lin_k_node(xn).view(b, n, H, d)
        v = self.lin_v_node(xn).view(b, n, H, d)
        s = torch.matmul(q.permute(0, 2, 1, 3), k.permute(0, 2, 3, 1)) / math.sqrt(d)  # [b, H, i, j]
        qk = factorised_queries(q.reshape(b * n, H, d), self.lin_k_edge, edge_norm)  # [bn, H, D]
        ev = e.reshape(b * n, n, D)
        s = s + torch.bmm(qk, ev.transpose(1, 2)).view(b, n, H, n).transpose(1, 2)
        s = s.masked_fill(~mask[:, None], torch.finfo(s.dtype).min)
        alpha = torch.softmax(s, dim=-1) * mask.any(dim=-1)[:, None, :, None].to(s.dtype)
        alpha = self.attn_drop(alpha)  # [b, H, i, j]
        m_node = torch.matmul(alpha, v.permute(0, 2, 1, 3)).transpose(1, 2).reshape(b * n, D)
        at = alpha.transpose(1, 2).reshape(b * n, H, n)
        m_edge = factorised_values(torch.bmm(at, ev), at.sum(-1), self.lin_v_edge, edge_norm)
        m = m_node + m_edge
        return self.gated_update(x.reshape(b * n, D), xn.reshape(b * n, D), m).view(b, n, D)


class GlobalInteractor(nn.Module):
    """``forward(batch, local_embed [A, D]) -> global_embed [K, A, D]``."""

    def __init__(
        self,
        embed_dim: int,
        num_modes: int = 6,
        num_heads: int = 8,
        num_layers: int = 3,
        dropout: float = 0.1,
        pair_budget: int = DEFAULT_PAIR_BUDGET,
    ) -> None:
        super().__init__()
        self.embed_dim = embed_dim
        self.num_modes = num_modes
        self.pair_budget = pair_budget
        self.rel_embed = MultipleInputEmbedding([2, 2], embed_dim)
        self.global_interactor_layers = nn.ModuleList(
            [GlobalInteractorLayer(embed_dim, num_heads, dropout) for _ in range(num_layers)]
        )
        self.norm = nn.LayerNorm(embed_dim)
        self.multihead_proj = nn.Linear(embed_dim, num_modes * embed_dim)
        self.apply(init_weights)

    def forward(self, batch: Batch, local_embed: Tensor) -> Tensor:
        A, D = local_embed.shape
        K = self.num_modes
        sizes = (batch.agent_ptr[1:] - batch.agent_ptr[:-1]).tolist()
        edge_norm = self.rel_embed.aggr_embed[3]
        ws = self.rel_embed.fused_weights()
        outs = []
        for b0, b1 in scene_groups([int(c) ** 2 for c in sizes], self.pair_budget):
            a0, a1 = int(batch.agent_ptr[b0]), int(batch.agent_ptr[b1])
            nb, n = b1 - b0, int(max(sizes[b0:b1]))
            bl = batch.batch[a0:a1] - b0
            sl = batch.agent_slot[a0:a1]
            x = local_embed.new_zeros(nb, n, D)
            x = x.index_put((bl, sl), local_embed[a0:a1])
            P = local_embed.new_zeros(nb, n, 2)
            P[bl, sl] = batch.positions[a0:a1, -1]
            th = local_embed.new_zeros(nb, n)
            th[bl, sl] = batch.theta[a0:a1]
            V = torch.zeros(nb, n, dtype=torch.bool, device=x.device)
            V[bl, sl] = batch.obs_valid[a0:a1, -1]
            mask = V[:, :, None] & V[:, None, :] & ~torch.eye(n, dtype=torch.bool, device=x.device)
            c, s = torch.cos(th), torch.sin(th)
            dp = P[:, None, :, :] - P[:, :, None, :]  # [nb, i, j, 2] = p_j - p_i
            ci, si = c[:, :, None], s[:, :, None]
            one = torch.ones_like(dp[..., 0])
            u = torch.stack(
                [
                    ci * dp[..., 0] + si * dp[..., 1],
                    -si * dp[..., 0] + ci * dp[..., 1],
                    one,
                    c[:, None, :] * ci + s[:, None, :] * si,  # cos(theta_j - theta_i)
                    s[:, None, :] * ci - c[:, None, :] * si,  # sin(theta_j - theta_i)
                    one,
                ],
                dim=-1,
            )  # [nb, n, n, 6]
            e = self.rel_embed.fused(u.view(-1, 6), output="normalised", weights=ws, augmented=True).view(
                nb, n, n, D
            )
            for layer in self.global_interactor_layers:
                x = layer(x, e, mask, edge_norm)
            outs.append(x[bl, sl])
        x = outs[0] if len(outs) == 1 else torch.cat(outs)
        x = self.multihead_proj(self.norm(x)).view(A, K, D)
        return x.transpose(0, 1)  # [K, A, D]
