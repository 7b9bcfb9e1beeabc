"""Error Regression baseline: an MLP on a trained model's frozen latent features predicting its error.

Latent features (``latent_features``), per agent, from ``HiVT.encode`` with the weights frozen:

    z = [ local_embed,  mean_k global_embed_k,  sum_k pi_k global_embed_k ]        [A, 3D]

i.e. the agent's local (history + neighbours + map) embedding, the mode-averaged global interaction
embedding, and the same weighted by the model's own mode probabilities (the decoder is run once to
get pi). These are exactly the inputs the decoder sees, summarised over modes.

Regressor (``ErrorRegressor``): standardised inputs -> Linear-ReLU-Linear-ReLU-Linear (hidden
128, 64 by default) trained with Adam + weight decay on the MSE of ``log1p(error)`` (errors in
metres are heavy tailed; the log target keeps a few large misses from dominating the fit).
``predict`` returns ``expm1`` of the output, clamped at 0: a predicted error in metres, used as the
agent's uncertainty (only its ordering matters for the rejection curves). Training target: minADE or
wADE of each agent (``TARGETS``). Seeded: initialisation and mini-batch order come from
``torch.Generator(seed)``; the last ``val_fraction`` (seeded split) monitors early stopping.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from model.device import encode_decode
from model.features import Batch

TARGETS = ("minADE", "wADE")


def pool_latent(local_embed: Tensor, global_embed: Tensor, pi: Tensor) -> Tensor:
    """``[local, mean_k global_k, sum_k pi_k global_k]``.

    Shapes: local ``[A, D]``, global ``[K, A, D]``, pi ``[A, K]`` -> ``[A, 3D]``."""
    w = pi.t().unsqueeze(-1).to(global_embed.dtype)  # [K, A, 1]
    return torch.cat([local_embed, global_embed.mean(0), (w * global_embed).sum(0)], dim=-1)


@torch.no_grad()
def latent_features(model: nn.Module, batch: Batch) -> Tensor:
    """``[A, 3D]`` frozen latent features of every agent of ``batch`` (see module doc); the
    model's mode (train / eval) is restored afterwards."""
    was = model.training
    model.eval()
    try:
        local, glob, out = encode_decode(model, batch)  # [A, D], [K, A, D], on the model's device
    finally:
        model.train(was)
    return pool_latent(local, glob, out.pi)


class _MLP(nn.Module):
    def __init__(self, in_dim: int, hidden: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        d = in_dim
        for h in hidden:
            layers += [nn.Linear(d, h), nn.ReLU()]
            d = h
        layers.append(nn.Linear(d, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1)


@dataclass
class ErrorRegressorConfig:
    hidden: tuple[int, ...] = (128, 64)
    epochs: int = 200
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.1
    patience: int = 20
    seed: int = 0


class ErrorRegressor:
    """Fitted error regressor; ``predict(features)`` -> predicted error (metres, >= 0)."""

    def __init__(
        self,
        net: _MLP,
        mean: Tensor,
        std: Tensor,
        target: str,
        config: ErrorRegressorConfig,
        history: list[dict],
    ):
        self.net, self.mean, self.std = net, mean, std
        self.target, self.config, self.history = target, config, history

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.net.parameters())

    @torch.no_grad()
    def predict(self, features) -> np.ndarray:
        x = torch.as_tensor(
            np.asarray(features, np.float32) if not isinstance(features, Tensor) else features,
            dtype=torch.float32,
        )
        self.net.eval()
        return torch.expm1(self.net((x - self.mean) / self.std)).clamp(min=0.0).numpy().astype(np.float64)

    @classmethod
    def fit(
        cls, features, errors, target: str = "minADE", config: ErrorRegressorConfig | None = None
    ) -> ErrorRegressor:
        """Fit on ``features [N, F]`` and the model's per-agent ``errors [N]`` (metres)."""
        cfg = config or ErrorRegressorConfig()
        if target not in TARGETS:
            raise ValueError(f"error target must be one of {TARGETS}, got {target!r}")
        x = torch.as_tensor(np.asarray(features, np.float32))
        e = torch.as_tensor(np.asarray(errors, np.float64), dtype=torch.float32)
        if x.ndim != 2 or x.shape[0] != e.shape[0] or x.shape[0] < 2:
            raise ValueError(
                f"need features [N, F] and errors [N] with N >= 2, got {tuple(x.shape)}, {tuple(e.shape)}"
            )
        if not torch.isfinite(x).all() or not torch.isfinite(e).all():
            raise ValueError("non-finite features or errors")
        y = torch.log1p(e.clamp(min=0.0))
        gen = torch.Generator().manual_seed(cfg.seed)
        n = x.shape[0]
        perm = torch.randperm(n, generator=gen)
        n_val = round(cfg.val_fraction * n) if n >= 20 else 0
        val_idx, tr_idx = perm[:n_val], perm[n_val:]
        mean = x[tr_idx].mean(0)
        std = x[tr_idx].std(0, unbiased=False).clamp(min=1e-6)
        xs = (x - mean) / std
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            net = _MLP(x.shape[1], tuple(cfg.hidden))
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        best, best_state, bad = float("inf"), copy.deepcopy(net.state_dict()), 0
        history: list[dict] = []
        for epoch in range(cfg.epochs):
            net.train()
            order = tr_idx[torch.randperm(tr_idx.numel(), generator=gen)]
            tot = 0.0
            for i in range(0, order.numel(), cfg.batch_size):
                j = order[i : i + cfg.batch_size]
                loss = ((net(xs[j]) - y[j]) ** 2).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot += float(loss.detach()) * j.numel()
            row = {"epoch": epoch, "train_mse": tot / max(tr_idx.numel(), 1)}
            if n_val:
                net.eval()
                with torch.no_grad():
                    row["val_mse"] = float(((net(xs[val_idx]) - y[val_idx]) ** 2).mean())
                score = row["val_mse"]
            else:
                score = row["train_mse"]
            history.append(row)
            if score < best - 1e-6:
                best, best_state, bad = score, copy.deepcopy(net.state_dict()), 0
            else:
                bad += 1
                if bad >= cfg.patience:
                    break
        net.load_state_dict(best_state)
        net.eval()
        return cls(net, mean, std, target, cfg, history)


__all__ = ["TARGETS", "ErrorRegressor", "ErrorRegressorConfig", "latent_features", "pool_latent"]
