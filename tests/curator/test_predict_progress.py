"""``curator predict`` shows a progress bar of scenarios on stderr (a real model on a real corpus)."""

import re
import subprocess
import sys

import pyarrow.parquet as pq

from curator.predict import corpus_size
from tests.helpers import tiny_corpus_and_model


def test_predict_shows_progress_to_the_corpus_size(tmp_path):
    corpus, model = tiny_corpus_and_model(tmp_path, scenarios=20, seed=5, shard_size=8)
    assert corpus_size(corpus) == 20 and corpus_size(corpus / "shard-00002.tracks.parquet") == 4
    p = subprocess.run([sys.executable, "-m", "curator.cli", "predict", "--model", str(model), "--data", str(corpus),
                        "--out", str(tmp_path / "pred.parquet"), "--batch-size", "4"],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert re.search(r"predict: 100%.*\b20/20\b", p.stderr), p.stderr  # the bar ends at the scenario count
    ids = set(pq.read_table(tmp_path / "pred.parquet", columns=["scenario_id"]).column(0).to_pylist())
    assert len(ids) == 20
