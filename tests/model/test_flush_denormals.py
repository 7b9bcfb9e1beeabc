"""model.device.flush_denormals: subnormal float32 values become zero on every intra-op thread when it
runs before the threads exist (how the CLI, the experiment workers and DDP ranks call it), and
``train`` sets it for its own thread. Each case runs in a fresh interpreter: the setting is global."""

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


def test_train_sets_it_for_its_thread(tmp_path) -> None:
    code = ("import torch; from tests.helpers import tiny_corpus_and_model; from pathlib import Path; "
            f"tiny_corpus_and_model(Path({str(tmp_path)!r}), 6, 0); "
            "print(float(torch.tensor([1e-39]) * 1.0))")
    assert _run(code) == "0.0"
