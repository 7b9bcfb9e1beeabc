"""Refit a *shipped* reference model's novelty estimator by its recipe, without its training run.

``curator reference ship --refit-novelty`` needs the run directory the model was trained in; a shipped
model outlives it (machines are replaced, runs are not committed). The weights stay as shipped, so
only what the novelty estimator changes is rewritten: the checkpoint's estimator, the novelty figures
in ``metrics.json`` and the card's U-quality / new-source tables. The training data are prepared
again from the recipe and must hash as the checkpoint's did; the re-evaluation must reproduce the
card's test accuracy. Anything else is refused, and nothing is written until every check passed.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from curator.reference import REFERENCE_DIR, RECIPES, SEED_FIGURES, lookup_figure, prepare_data
from curator.signal_report import quality_markdown
from storage.errors import DataError, NotFoundError
from storage.uri import atomic_write_bytes, atomic_write_json, json_safe

CARD_QUALITY_HEADING = "## U quality"
CARD_NEXT_HEADING = "## Seeds"
NOTE_PREFIX = "- novelty: `"  # the card line a refit writes (and a later refit replaces)
ACCURACY_TOLERANCE = 1e-5  # the same weights on the same data: float rounding only


def _check_same_training_data(items: list, checkpoint_meta: dict, corpus: Path) -> None:
    from curator.training_data import data_hash

    want, got = checkpoint_meta.get("data_hash"), data_hash(items)
    if want and got != want:
        raise DataError(corpus, f"the recipe's training data hash {got[:12]} differs from the shipped model's "
                                f"{want[:12]}: refitting would fit another data set's novelty", "data_hash")


def _check_same_accuracy(row: dict, shipped_test: dict, metrics_path: Path) -> None:
    for k in ("minADE", "minFDE", "MR"):
        old = shipped_test.get(k)
        if isinstance(old, (int, float)) and abs(row[k] - old) > ACCURACY_TOLERANCE:
            raise DataError(metrics_path, f"test {k} {row[k]:.6f} differs from the card's {old:.6f}: not the "
                                          "shipped weights or not the shipped test set", f"test.{k}")


def card_with_quality(card: str, row: dict, note: str) -> str:
    """``card`` with its U-quality and new-source section replaced by ``row``'s, and ``note`` as the
    last line of its bullet list (before the curve)."""
    start = card.find(CARD_QUALITY_HEADING)
    if start < 0:
        raise DataError(None, f"the card has no '{CARD_QUALITY_HEADING}' section to replace", "card.md")
    end = card.find(CARD_NEXT_HEADING, start)
    head = "\n".join(ln for ln in card[:start].rstrip("\n").split("\n") if not ln.startswith(NOTE_PREFIX))
    curve = head.rfind("\n\n![")
    head = f"{head[:curve]}\n- {note}{head[curve:]}" if curve >= 0 else f"{head}\n- {note}"
    quality = "\n".join(quality_markdown([row])).rstrip("\n")
    return f"{head}\n{quality}\n" + (f"\n{card[end:]}" if end >= 0 else "")


def _updated_metrics(metrics: dict, row: dict, estimator: str, commit: str) -> dict:
    out = {**metrics, "u_quality": row.get("u_quality"), "new_source": row.get("new_source"),
           "novelty_estimator": {"name": estimator, "refitted_at": commit or None}}
    seeds = out.get("seeds")
    if seeds:  # the shipped seed's own novelty figures follow the new estimator
        runs = [dict(r, test={**r["test"], **{label: lookup_figure(row, keys) for label, keys in SEED_FIGURES
                                               if "novelty" in label}})
                if r["seed"] == seeds["shipped_seed"] else r for r in seeds["runs"]]
        out["seeds"] = {**seeds, "runs": runs}
    return out


def refit_shipped_novelty(name: str, work: Path, shared: Path | None, commit: str = "") -> dict:
    """Fit ``reference:<name>``'s novelty estimator again by its recipe on the recipe's training data,
    re-evaluate on its test and new-source sets and rewrite the checkpoint, metrics.json and card."""
    from curator.evaluate import evaluate
    from curator.train import fit_novelty_into, load_scene_features
    from curator.training_data import training_items
    from model.checkpoint import load_model

    if name not in RECIPES:
        raise NotFoundError(None, f"no recipe {name!r} (recipes: {', '.join(RECIPES)})")
    target = REFERENCE_DIR / name
    if not (target / "model.pt").exists():
        raise NotFoundError(target, f"reference:{name} is not shipped")
    estimator = RECIPES[name].train_config().novelty_estimator
    data = prepare_data(name, Path(work), shared, keep_training_sets=True)
    staged = Path(work) / "refit" / "run" / "model.pt"  # "run": the card's rows are named after it
    staged.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(target / "model.pt", staged)
    lm = load_model(staged)
    items = training_items(load_scene_features(data["train"], lm.feature_config), lm.meta)
    _check_same_training_data(items, lm.meta, data["train"][0])
    fit_novelty_into(staged, items, seed=0, estimator=estimator)
    report = evaluate(data["test"][0], [staged], None, None, Path(work) / "refit-eval", batch_size=32,
                      ood_data=data["ood"][0] if data.get("ood") else None, plots=False, progress=True)
    row = report["rows"][0]
    metrics_path = target / "metrics.json"
    metrics = json.loads(metrics_path.read_text())
    _check_same_accuracy(row, metrics.get("test") or {}, metrics_path)
    note = (f"{NOTE_PREFIX[2:]}{estimator}` (the recipe's estimator), refitted on the training data at "
            f"{commit or 'n/a'} by `curator reference refit-novelty {name}`; the weights are the shipped ones")
    card = card_with_quality((target / "card.md").read_text(), row, note)
    atomic_write_bytes(target / "model.pt", staged.read_bytes())  # every check passed: replace the three files
    atomic_write_json(metrics_path, json_safe(_updated_metrics(metrics, row, estimator, commit)))
    atomic_write_bytes(target / "card.md", card.encode())
    return {"model": str(target / "model.pt"), "estimator": estimator,
            "novelty": (row.get("u_quality") or {}).get("novelty"),
            "new_source_auroc": (row.get("new_source") or {}).get("auroc")}


__all__ = ["card_with_quality", "refit_shipped_novelty"]
