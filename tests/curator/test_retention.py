"""Retention plans: budget and protection hold, apply + revert restores every shard byte for byte
(real shards, real score files, real SQLite catalogue)."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest

from curator.retention import RetentionSpec, apply_plan, plan_retention, revert_plan
from curator.score import score
from storage.catalogue import Catalogue, StateError
from storage.errors import ValueRangeError
from storage.registry import get_plan
from storage.shards import ShardReader, iter_corpus
from tests.helpers import tiny_corpus_and_model


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    d = tmp_path_factory.mktemp("retention")
    _, model = tiny_corpus_and_model(d, scenarios=36, seed=11)
    return d, model


def _digests(corpus: Path) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(corpus.glob("*.parquet"))}


def test_plan_respects_budget_and_protection_then_apply_and_revert(scored, tmp_path):
    d, model = scored
    corpus = tmp_path / "corpus"
    shutil.copytree(d / "corpus", corpus)
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    shards = cat.register_corpus(corpus)
    run = score(cat, model, scores_root=tmp_path / "scores", progress=False)
    sizes = {m["scenario_id"]: m["size_bytes"] for sh in shards for m in ShardReader(sh.path).index}
    total = sum(sizes.values())
    # protect one selection: the 5 lowest-U scenarios (they would be dropped first otherwise)
    from storage.scores import ScoreStore

    with ScoreStore(tmp_path / "scores") as store:
        t = store.scenario_scores(run.id, ascending=True, limit=5)
        low = t.column("scenario_id").to_pylist()
    protected_sel = cat.create_selection("manual", {"count": 5}, 0, {"note": "validation"}, low,
                                         hashlib.sha256(",".join(low).encode()).hexdigest(), scoring_run_id=run.id)
    budget = total // 2
    before = _digests(corpus)
    summary = plan_retention(cat, tmp_path / "scores", RetentionSpec(budget_bytes=budget, run_id=run.id,
                             protected_selections=[protected_sel.id]), out_dir=tmp_path / "plans")
    plan = get_plan(cat, summary["plan_id"])
    assert summary["kept_bytes"] <= budget and summary["kept_bytes"] == sum(sizes[i] for i in plan.keep)
    assert set(low) <= set(plan.keep) and not set(low) & set(plan.drop)  # protected never dropped
    assert sorted(plan.keep + plan.drop) == sorted(sizes)  # every stored scenario is in exactly one list
    assert summary["curve"]["bytes"][-1] == total and Path(summary["plot"]).stat().st_size > 5000
    # greedy by value: every dropped unprotected scenario is either less uncertain than the least
    # uncertain kept unprotected one, or too big for the space that was left
    with ScoreStore(tmp_path / "scores") as store:
        t = store.scenario_scores(run.id)
    u = dict(zip(t.column("scenario_id").to_pylist(), t.column("score").to_pylist()))
    kept_u = [u[i] for i in plan.keep if i not in low]
    room = budget - summary["kept_bytes"]
    for i in plan.drop:
        assert u[i] <= max(kept_u) and (u[i] <= min(kept_u) or sizes[i] > room)
    assert _digests(corpus) == before  # planning touches nothing

    applied = apply_plan(cat, plan.id, tmp_path / "archive")
    assert applied.status == "applied"
    remaining = {s.scenario_id for s in iter_corpus(corpus)}
    assert remaining == set(plan.keep)
    for sh in cat.list_shards():
        if sh.state == "active":  # rewritten shards verify against their new registered checksum
            assert hashlib.sha256(Path(sh.path).read_bytes()).hexdigest() == sh.checksum
    with pytest.raises(StateError, match="applied"):
        apply_plan(cat, plan.id, tmp_path / "archive")

    revert_plan(cat, plan.id)
    assert _digests(corpus) == before  # byte for byte
    assert [(s.checksum, s.state) for s in cat.list_shards()] == [(s.checksum, "active") for s in shards]
    assert get_plan(cat, plan.id).status == "reverted"
    again = score(cat, run_id=None, model_path=model, scores_root=tmp_path / "scores2", progress=False)
    assert again.status == "succeeded"  # the restored shards pass their checksum checks


def test_bad_plans_are_refused(scored, tmp_path):
    d, model = scored
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    shards = cat.register_corpus(d / "corpus")
    with pytest.raises(ValueRangeError, match="run_id"):
        plan_retention(cat, tmp_path / "s", RetentionSpec(budget_bytes=10))
    with pytest.raises(ValueRangeError, match="over the budget"):
        plan_retention(cat, tmp_path / "s", RetentionSpec(budget_bytes=10, strategy="random",
                                                          protected_shards=[shards[0].id]))
    rnd = plan_retention(cat, tmp_path / "s", RetentionSpec(budget_bytes=10**9, strategy="random", seed=3))
    assert rnd["drop_count"] == 0  # everything fits
    a = plan_retention(cat, tmp_path / "s", RetentionSpec(budget_bytes=50_000, strategy="random", seed=3))
    b = plan_retention(cat, tmp_path / "s", RetentionSpec(budget_bytes=50_000, strategy="random", seed=3))
    assert get_plan(cat, a["plan_id"]).keep == get_plan(cat, b["plan_id"]).keep  # seeded


def test_revert_with_an_archived_file_gone_refuses_and_changes_nothing(scored, tmp_path):
    d, model = scored
    corpus = tmp_path / "corpus"
    shutil.copytree(d / "corpus", corpus)
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    cat.register_corpus(corpus)
    run = score(cat, model, scores_root=tmp_path / "scores", progress=False)
    total = sum(s.bytes for s in cat.list_shards())
    summary = plan_retention(cat, tmp_path / "scores", RetentionSpec(budget_bytes=total // 2, run_id=run.id),
                             out_dir=tmp_path / "plans")
    plan = get_plan(cat, summary["plan_id"])
    apply_plan(cat, plan.id, tmp_path / "archive")
    after_apply = _digests(corpus)
    rows = [(s.checksum, s.state) for s in cat.list_shards()]
    archived = sorted((tmp_path / "archive").rglob("*.parquet"))
    archived[0].unlink()  # an operator cleaned the archive by hand
    with pytest.raises(StateError, match="cannot be reverted: 1 archived file") as err:
        revert_plan(cat, plan.id)
    assert archived[0].name in str(err.value) and "nothing was changed" in str(err.value)
    assert _digests(corpus) == after_apply  # no shard was deleted or half-restored
    assert [(s.checksum, s.state) for s in cat.list_shards()] == rows
    assert get_plan(cat, plan.id).status == "applied"
