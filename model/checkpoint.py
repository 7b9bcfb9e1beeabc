"""Checkpoints: one file holding weights + full configuration + training history.

``load_model`` rebuilds the network from the stored configuration alone, so a checkpoint can be
used without the training code path (scoring, the API, evaluation).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from model.device import resolve_device
from model.features import FeatureConfig
from model.hivt import HiVT, ModelConfig
from model.novelty import Novelty, novelty_from_dict
from storage.errors import CorruptFileError, NotFoundError

FORMAT = "curator-checkpoint-v1"
# shipped reference models (curator.reference trains them): ``reference:<name>`` anywhere a checkpoint
# path is accepted (CLI, API, jobs) means ``reference_models/<name>/model.pt`` of this package
REFERENCE_PREFIX = "reference:"
REFERENCE_DIR = Path(__file__).resolve().parent / "reference_models"


def shipped_references() -> list[str]:
    """Names of the reference models shipped in this package (those with a model.pt)."""
    if not REFERENCE_DIR.exists():
        return []
    return sorted(p.name for p in REFERENCE_DIR.iterdir() if (p / "model.pt").exists())


def resolve_checkpoint(path: str | Path) -> Path:
    """``reference:<name>`` -> the shipped checkpoint; any other path unchanged."""
    text = str(path)
    if not text.startswith(REFERENCE_PREFIX):
        return Path(path)
    name = text[len(REFERENCE_PREFIX):]
    shipped = shipped_references()
    if name not in shipped:
        raise NotFoundError(None, f"unknown reference model {name!r}; shipped: {', '.join(shipped) or 'none'}")
    return REFERENCE_DIR / name / "model.pt"


@dataclass
class LoadedModel:
    model: HiVT
    model_config: ModelConfig
    feature_config: FeatureConfig
    meta: dict = field(default_factory=dict)  # history, train config, data hash, parent, ...
    path: str = ""
    novelty: Novelty | None = None  # the training set's latent density / k-NN (None: not fitted)

    @property
    def head(self) -> str:
        return self.model_config.head


def save_checkpoint(path: Path, model: HiVT, model_config: ModelConfig, feature_config: FeatureConfig,
                    meta: dict | None = None, training_state: dict | None = None,
                    novelty: Novelty | None = None) -> Path:
    """Atomically write a checkpoint (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "model_config": model_config.to_dict(),
        "feature_config": asdict(feature_config),
        "state_dict": model.state_dict(),
        "meta": meta or {},
    }
    if training_state is not None:
        payload["training_state"] = training_state
    if novelty is not None:
        payload["novelty"] = novelty.to_dict()
    return _atomic_save(payload, path)


def _atomic_save(payload: dict, path: Path) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def read_checkpoint(path: Path) -> dict:
    path = resolve_checkpoint(path)
    if path.is_dir():
        path = path / "model.pt"
    if not path.exists():
        raise NotFoundError(path, "checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for a broken file
        raise CorruptFileError(path, f"not a readable checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CorruptFileError(path, f"not a {FORMAT} file")
    payload["_path"] = str(path)
    return payload


def load_model(path: Path, dropout_at_inference: bool = False, device: str | torch.device | None = None) -> LoadedModel:
    """Rebuild the model from a checkpoint file (or a run directory holding ``model.pt``), on
    ``device`` (``model.device.resolve_device``; default CPU)."""
    payload = read_checkpoint(path)
    mcfg = ModelConfig.from_dict(payload["model_config"])
    fcfg = FeatureConfig(**payload["feature_config"])
    model = HiVT(mcfg)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as exc:
        raise CorruptFileError(payload["_path"], f"weights do not match the stored configuration ({exc})") from None
    model.to(resolve_device(device)).eval()
    if dropout_at_inference:
        for m in model.modules():
            if isinstance(m, torch.nn.Dropout):
                m.train()
    novelty = novelty_from_dict(payload["novelty"]) if payload.get("novelty") else None
    return LoadedModel(model=model, model_config=mcfg, feature_config=fcfg, meta=payload.get("meta", {}),
                       path=payload["_path"], novelty=novelty)


def set_mode_temperature(path: Path, temperature: float | None, rule: str | None = None) -> Path:
    """Rewrite a checkpoint with ``model_config.mode_temperature`` set (weights unchanged) and the
    rule that fitted it in ``meta["mode_calibration"]``."""
    payload = read_checkpoint(path)
    target = Path(payload.pop("_path"))
    payload["model_config"] = {**payload["model_config"], "mode_temperature": temperature}
    if rule is not None:
        payload["meta"] = {**payload.get("meta", {}), "mode_calibration": rule}
    return _atomic_save(payload, target)


def attach_novelty(path: Path, novelty: Novelty) -> Path:
    """Rewrite a checkpoint file with ``novelty`` stored in it (weights and metadata unchanged)."""
    payload = read_checkpoint(path)
    target = Path(payload.pop("_path"))
    payload["novelty"] = novelty.to_dict()
    return _atomic_save(payload, target)
