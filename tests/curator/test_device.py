"""--device plumbing (model.device): resolution and its errors, the CPU round trip every inference
path goes through, training with an explicit device. A CUDA run is in benchmarks/gpu_check.py (it
needs a GPU; this machine has none)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from curator.train import TrainConfig, train
from model.checkpoint import load_model
from model.decoder import DecoderOutput
from model.device import encode_decode, float32, resolve_device, to_cpu_float
from model.features import build_features, collate
from storage.errors import InputError
from storage.shards import iter_corpus
from tests.helpers import tiny_corpus_and_model

NO_CUDA = not torch.cuda.is_available()


def test_resolve_device_cpu_auto_and_errors() -> None:
    assert resolve_device(None) == torch.device("cpu") == resolve_device("cpu")
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(InputError) as e:
        resolve_device("tpu")
    assert e.value.field == "device" and "tpu" in str(e.value)
    if NO_CUDA:
        with pytest.raises(InputError) as e:
            resolve_device("cuda:1")
        assert e.value.field == "device" and "no CUDA" in str(e.value)


def test_low_precision_outputs_come_back_as_cpu_float32() -> None:
    t = torch.randn(3, 2, 4, 2)
    out = DecoderOutput(loc=t.to(torch.bfloat16), pi=torch.softmax(torch.randn(3, 2), -1).half(),
                        mode_logits=torch.randn(3, 2, dtype=torch.bfloat16))
    back = to_cpu_float((out, torch.arange(3)))
    assert back[0].loc.dtype == torch.float32 and back[0].pi.dtype == torch.float32
    torch.testing.assert_close(back[0].loc, t, atol=0.05, rtol=0.02)  # bf16 keeps ~3 significant digits
    assert back[1].dtype == torch.int64  # integer tensors untouched
    assert float32(out).loc.dtype == torch.float32


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> tuple[Path, Path]:
    return tiny_corpus_and_model(tmp_path_factory.mktemp("device"), scenarios=16, seed=5)


def test_encode_decode_equals_the_plain_forward(tiny) -> None:
    corpus, model_path = tiny
    lm = load_model(model_path, device="cpu")
    b = collate([build_features(s, lm.feature_config) for s in list(iter_corpus(corpus))[:4]])
    with torch.no_grad():
        ref = lm.model(b)
        local, glob, out = encode_decode(lm.model, b)
    torch.testing.assert_close(out.loc, ref.loc)
    torch.testing.assert_close(out.pi, ref.pi)
    assert local.shape[0] == b.num_agents and glob.shape[1] == b.num_agents


def test_the_decoder_runs_in_float32_under_autocast(tiny) -> None:
    corpus, model_path = tiny
    lm = load_model(model_path, device="cpu")
    b = collate([build_features(s, lm.feature_config) for s in list(iter_corpus(corpus))[:4]])
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            local, glob = lm.model.encode(b)
            out = lm.model(b)
        ref = lm.model.decode(b, local.float(), glob.float())
        local32, _ = lm.model.encode(b)
    assert not torch.equal(local, local32)  # the backbone did run in bf16
    assert out.loc.dtype == out.pi.dtype == torch.float32
    torch.testing.assert_close(out.loc, ref.loc, rtol=0, atol=0)
    torch.testing.assert_close(out.pi, ref.pi, rtol=0, atol=0)


def test_training_with_explicit_cpu_device_is_the_default_run(tiny, tmp_path: Path) -> None:
    corpus, _ = tiny
    cfg = dict(epochs=1, batch_size=8, threads=1, novelty=False)
    a = train(corpus, tmp_path / "a", progress=False, config=TrainConfig(**cfg), model_overrides={"embed_dim": 16})
    b = train(corpus, tmp_path / "b", progress=False, config=TrainConfig(**cfg, device="cpu"),
              model_overrides={"embed_dim": 16})
    assert a.history[0]["train_loss"] == b.history[0]["train_loss"]
    assert json.loads((tmp_path / "b" / "config.json").read_text())["train_config"]["device"] == "cpu"


def test_mixed_precision_on_cpu_trains_in_bf16_and_keeps_float32_weights(tiny, tmp_path: Path) -> None:
    corpus, _ = tiny
    cfg = dict(epochs=1, batch_size=8, threads=1, novelty=False)
    a = train(corpus, tmp_path / "a", progress=False, config=TrainConfig(**cfg), model_overrides={"embed_dim": 16})
    b = train(corpus, tmp_path / "b", progress=False, config=TrainConfig(**cfg, mixed_precision=True),
              model_overrides={"embed_dim": 16})
    la, lb = a.history[0]["train_loss"], b.history[0]["train_loss"]
    assert la != lb and lb == pytest.approx(la, rel=0.05)  # other rounding, the same training
    weights = load_model(tmp_path / "b" / "model.pt", device="cpu").model.state_dict().values()
    assert all(w.dtype == torch.float32 for w in weights if w.is_floating_point())
    assert json.loads((tmp_path / "b" / "config.json").read_text())["train_config"]["mixed_precision"] is True


@pytest.mark.skipif(not NO_CUDA, reason="checks the message shown when no GPU is visible")
@pytest.mark.parametrize("command", ["train", "predict", "evaluate", "score"])
def test_cli_device_cuda_without_gpu_is_a_clear_error(tiny, tmp_path: Path, command: str) -> None:
    corpus, model_path = tiny
    args = {
        "train": ["train", "--data", str(corpus), "--out", str(tmp_path / "run"), "--epochs", "1"],
        "predict": ["predict", "--model", str(model_path), "--data", str(corpus), "--out", str(tmp_path / "p.parquet")],
        "evaluate": ["evaluate", "--model", str(model_path), "--data", str(corpus), "--out", str(tmp_path / "ev")],
        "score": ["--catalogue", f"sqlite:///{tmp_path / 'c.db'}", "score", "--model", str(model_path)],
    }[command]
    res = subprocess.run([sys.executable, "-m", "curator.cli", *args, "--device", "cuda"], capture_output=True,
                         text=True, timeout=600)
    assert res.returncode == 2, res.stderr
    assert "device" in res.stderr and "no CUDA" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "p.parquet").exists()
