"""Data-parallel training (PyTorch DDP over gloo, 2 processes on loopback) follows the 1-process loss
trajectory and writes the same kind of checkpoint."""

import pytest

from curator.train import TrainConfig, train, train_distributed
from model.checkpoint import load_model
from storage.shards import write_corpus
from storage.synthetic import SyntheticConfig, generate_scenarios

CFG = SyntheticConfig(num_observed=20, num_future=30, min_agents=6, max_agents=10)


@pytest.mark.slow
def test_two_ranks_match_one_process(tmp_path):
    write_corpus(tmp_path / "corpus", generate_scenarios(48, seed=5, config=CFG), source="synthetic", shard_size=24)
    # no dropout: the only difference left between the runs is how each batch's loss is averaged
    # (per rank, then over ranks, vs over the whole batch)
    kw = dict(head="evidential", config=TrainConfig(epochs=3, batch_size=8, threads=1, patience=50),
              model_overrides={"embed_dim": 16, "dropout": 0.0}, progress=False)
    one = train(tmp_path / "corpus", tmp_path / "one", **kw)
    two = train_distributed(2, tmp_path / "corpus", tmp_path / "two", **kw)
    assert len(one.history) == len(two.history) == 3
    for a, b in zip(one.history, two.history):
        assert b["train_loss"] == pytest.approx(a["train_loss"], rel=0.03)
        assert b["val_minFDE"] == pytest.approx(a["val_minFDE"], rel=0.05)
    assert one.history[0]["train_loss"] != two.history[0]["train_loss"]  # really two different runs
    lm = load_model(two.model_path)  # the same checkpoint format a local run writes
    assert lm.head == "evidential" and lm.model_config.embed_dim == 16
    assert two.num_train == one.num_train and two.parameters == one.parameters
    assert (tmp_path / "two" / "last.pt").exists()
