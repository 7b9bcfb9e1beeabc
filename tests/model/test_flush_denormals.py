"""model.device.flush_denormals / flushed_denormals: subnormal float32 values become zero on every
intra-op thread when it runs before the threads exist (how the CLI, the experiment workers and DDP
ranks call it); ``train`` flushes them during its loop only and gives the caller back IEEE floats.
Each case runs in a fresh interpreter: the setting belongs to the process's threads."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def _run(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    return out.stdout.strip().splitlines()[-1]


def test_subnormals_flush_to_zero_on_every_thread_when_set_first() -> None:
    code = ("import torch; from model.device import flush_denormals; ok = flush_denormals(); "
            "torch.set_num_threads(2); x = torch.full((4_000_000,), 1e-39); "
            "print(ok, int((x * 1.0).count_nonzero()))")
    assert _run(code) == "True 0"
    # without it, the same product keeps its subnormals (the check above can fail)
    assert _run("import torch; torch.set_num_threads(2); x = torch.full((4_000_000,), 1e-39); "
                "print(int((x * 1.0).count_nonzero()))") == "4000000"


def test_the_block_restores_ieee_floats() -> None:
    code = ("from model.device import denormals_flushed, flushed_denormals; before = denormals_flushed(); "
            "cm = flushed_denormals(); cm.__enter__(); inside = denormals_flushed(); cm.__exit__(None, None, None); "
            "print(before, inside, denormals_flushed())")
    assert _run(code) == "False True False"


def test_train_flushes_during_its_loop_and_restores_after(tmp_path) -> None:
    code = (
        "from pathlib import Path; from curator.train import TrainConfig, train; "
        "from model.device import denormals_flushed; from storage.shards import write_corpus; "
        "from storage.synthetic import generate_scenarios; from tests.helpers import TINY_CORPUS_CONFIG; "
        f"root = Path({str(tmp_path)!r}); "
        "write_corpus(root / 'c', generate_scenarios(6, seed=0, config=TINY_CORPUS_CONFIG), source='synthetic'); "
        "seen = []; "
        "train(root / 'c', root / 'run', progress=False, config=TrainConfig(epochs=1, batch_size=8, threads=1), "
        "model_overrides={'embed_dim': 16}, on_epoch=lambda row: seen.append(denormals_flushed())); "
        "print(seen, denormals_flushed())")
    assert _run(code) == "[True] False"
