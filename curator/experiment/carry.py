"""A seed in progress, carried to another machine through the records directory.

A driving seed takes hours; a machine may be replaced before it ends. Beside the finished seeds'
records (:mod:`.seed_records`), a seed in progress keeps ``seed-<s>.partial/`` there: the Base's
weights (the later steps score and start from them) and, for every other finished training, one
small JSON file with its result, its history and its test evaluation (each model's figures do not
depend on the others', :mod:`.evaluation`), so no other weights travel. A fresh ``--out`` with the same
records directory takes each carried training whose identity matches the task it would run instead of
training it again; the directory goes when the seed's record is written.

A training still in flight keeps its latest epoch there too, ``<row>.inflight/`` (its ``last.pt`` and
the best ``model.pt`` so far, written as each epoch ends): a fresh ``--out`` resumes it from that epoch
when its identity matches, instead of from the first (``train`` itself checks the data and settings
of the ``last.pt`` it resumes from once more).

A Full-from-scratch model also keeps its weights in ``seed-<s>.scratch/``, after the seed's record
too: the i.i.d. and shift runs of a data set train the same one (:func:`.training.shared_scratch`), so
the other run takes it from there (``--share-scratch-from`` the records directory) on any machine.

The identity covers everything a training's result depends on: the portable configuration, the seed,
the row, its training ids (the seed split and the selection) and validation ids, the data by content
(every scenario's fields, not the Parquet files, which another writer may encode otherwise) and the
digest of the weights it starts from, so a Base trained again to other weights carries nothing
downstream. (Not the selection's content hash: it names catalogue ids, which differ between machines.)
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import sys
from pathlib import Path

import torch

from curator.experiment.config import ExperimentConfig
from curator.experiment.evaluation import evaluate_models, single_test_corpus
from curator.experiment.progress import Progress
from curator.experiment.seed_records import data_digest, portable_fingerprint
from curator.experiment.training import copy_training, history_len, scratch_identity
from curator.steps import StepLog
from model.checkpoint import read_checkpoint
from storage.uri import atomic_write_bytes, atomic_write_json

PARTIAL_SUFFIX = ".partial"
INFLIGHT_SUFFIX = ".inflight"  # the latest epoch of a training in flight
SCRATCH_SUFFIX = ".scratch"  # a Full-from-scratch model kept for the other scenario's run
CARRY_VERSION = 2  # 2: the data by scenario content (1: by shard file)


def carry_dir(records: Path, seed: int) -> Path:
    return Path(records) / f"seed-{seed}{PARTIAL_SUFFIX}"


def weights_digest(checkpoint: Path) -> str:
    """SHA-256 of a checkpoint's parameters (names, shapes and bytes in key order), not of its file."""
    h = hashlib.sha256()
    for name, t in sorted(read_checkpoint(checkpoint)["state_dict"].items()):
        h.update(f"{name}:{tuple(t.shape)}:{t.dtype}".encode())
        h.update(t.detach().contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


def training_identity(task: dict, val_ids: list[str]) -> str:
    """SHA-256 of what the training ``task`` reads and its carried evaluation depends on (its paths
    left out; the data, the test set included, and the start weights by content)."""
    cfg = ExperimentConfig.from_dict(task["config"])
    init = weights_digest(Path(task["init"])) if task.get("init") else None
    blob = {"config": portable_fingerprint(cfg), "seed": task["seed"], "name": task["name"],
            "train": sorted(task["train_ids"]), "val": sorted(val_ids), "init": init,
            "data": data_digest([*cfg.data, *(cfg.val_data or []), *(cfg.test_data or [])])}
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()


def keep(records: Path, task: dict, val_ids: list[str], result: dict, evaluation: dict | None) -> Path:
    """Carry a finished training: the Base with its weights, any other row as one JSON file."""
    d = carry_dir(records, task["seed"])
    entry = {"version": CARRY_VERSION, "identity": training_identity(task, val_ids),
             "result": {k: v for k, v in result.items() if k != "model"},
             "history": json.loads((Path(task["out"]) / "history.json").read_text()), "evaluation": evaluation}
    if task["name"] == "base":
        copy_training(Path(task["out"]), d / "base", {"carried": True})
        (d / "base" / "shared.json").unlink(missing_ok=True)
    path = d / f"{task['name']}.json"
    atomic_write_json(path, entry)
    return path


def take(records: Path, task: dict, val_ids: list[str]) -> dict | None:
    """The carried entry of ``task`` when one with its identity is there (the Base's weights copied
    into the task's ``out``; every row's history written there), else None."""
    d = carry_dir(records, task["seed"])
    path = d / f"{task['name']}.json"
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if entry.get("version") != CARRY_VERSION or entry.get("identity") != training_identity(task, val_ids):
        return None
    out = Path(task["out"])
    if task["name"] == "base":
        if not (d / "base" / "model.pt").exists():
            return None
        copy_training(d / "base", out, {"carried_from": str(d)})
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "history.json", entry["history"])
    return {**entry, "path": str(path)}


def inflight_dir(records: Path, task: dict) -> Path:
    return carry_dir(records, task["seed"]) / f"{task['name']}{INFLIGHT_SUFFIX}"


def _epochs_in(checkpoint: bytes, section: str) -> int:
    """Epochs in a checkpoint's history: ``training_state`` of a last.pt, ``meta`` of a model.pt."""
    return len(torch.load(io.BytesIO(checkpoint), map_location="cpu", weights_only=False)[section]["history"])


def snapshot(records: Path, task: dict, identity: str) -> bool:
    """The latest finished epoch of ``task``'s training in flight into ``<row>.inflight/``; False when
    there is none to take now (no epoch yet, the run between two writes, or already finishing)."""
    out = Path(task["out"])
    try:
        if json.loads((out / "history.json").read_text()).get("stopped_by"):
            return False  # it ends now and is carried whole (keep)
        last, best = (out / "last.pt").read_bytes(), (out / "model.pt").read_bytes()
        epochs = _epochs_in(last, "training_state")
        if _epochs_in(best, "meta") > epochs:  # the next epoch's model.pt already: take it next time
            return False
    except (OSError, ValueError, KeyError, RuntimeError, EOFError):
        return False
    d = inflight_dir(records, task)
    d.mkdir(parents=True, exist_ok=True)
    (d / "identity.json").unlink(missing_ok=True)  # written last: a half-written snapshot is never taken
    atomic_write_bytes(d / "model.pt", best)
    atomic_write_bytes(d / "last.pt", last)
    atomic_write_json(d / "identity.json", {"version": CARRY_VERSION, "identity": identity, "epochs": epochs})
    return True


def resume_inflight(records: Path, task: dict, identity: str) -> int:
    """Epochs of ``task`` restored into its ``out`` from a snapshot with its identity (0: none, or this
    machine's own run is as far)."""
    d = inflight_dir(records, task)
    try:
        kept = json.loads((d / "identity.json").read_text())
        last = (d / "last.pt").read_bytes()
    except (OSError, ValueError):
        return 0
    out = Path(task["out"])
    if kept.get("version") != CARRY_VERSION or kept.get("identity") != identity or history_len(out) >= kept["epochs"]:
        return 0
    state = torch.load(io.BytesIO(last), map_location="cpu", weights_only=False)["training_state"]
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "model.pt", (d / "model.pt").read_bytes())
    atomic_write_bytes(out / "last.pt", last)
    atomic_write_json(out / "history.json", {"history": state["history"], "best": state["best"], "stopped_by": None})
    return kept["epochs"]


def scratch_dir(records: Path, seed: int) -> Path:
    return Path(records) / f"seed-{seed}{SCRATCH_SUFFIX}"


def _scratch_identity(task: dict, val_ids: list[str]) -> str:
    cfg = ExperimentConfig.from_dict(task["config"])
    own = scratch_identity(portable_fingerprint(cfg), task["seed"], task["train_ids"], val_ids)
    return hashlib.sha256(f"{own}:{data_digest([*cfg.data, *(cfg.val_data or [])])}".encode()).hexdigest()


def keep_scratch(records: Path, task: dict, val_ids: list[str]) -> None:
    """Full from scratch with its weights, kept after the seed's record too: the other scenario's run
    of the data set takes it (``--share-scratch-from`` this records directory) on any machine."""
    d = scratch_dir(records, task["seed"])
    copy_training(Path(task["out"]), d, {"kept": True})
    (d / "shared.json").unlink(missing_ok=True)
    atomic_write_json(d / "identity.json", {"version": CARRY_VERSION, "identity": _scratch_identity(task, val_ids)})


def carried_scratch(records: Path, task: dict, val_ids: list[str]) -> Path | None:
    """The Full-from-scratch kept in ``records`` that is exactly ``task``'s training, or None."""
    d = scratch_dir(records, task["seed"])
    try:
        kept = json.loads((d / "identity.json").read_text())
    except (OSError, ValueError):
        return None
    same = kept.get("version") == CARRY_VERSION and kept.get("identity") == _scratch_identity(task, val_ids)
    return d if same and (d / "model.pt").exists() else None


def drop_carried(records: Path, seed: int) -> None:
    """The seed is finished (its record written): its carried trainings are no longer needed."""
    shutil.rmtree(carry_dir(records, seed), ignore_errors=True)


class Carrier:
    """The runner's side: which seeds are carried, and the state steps a carried training finishes
    (``seed<s>/train/<row>`` with ``carried_from``, ``seed<s>/eval/<row>`` with its evaluation)."""

    def __init__(self, records: Path | None, cfg: ExperimentConfig, state: StepLog):
        self.records, self.cfg, self.state = records, cfg, state
        self._identities: dict[str, str] = {}

    def _identity(self, step: str, task: dict, sp: dict) -> str:
        if step not in self._identities:
            self._identities[step] = training_identity(task, sp["val"])
        return self._identities[step]

    def snapshot(self, step: str, task: dict, sp: dict) -> None:
        """A training in flight finished an epoch: keep it in the partial seed (``<row>.inflight/``)."""
        if self.on(task["seed"]) and not self.state.done(step):
            try:
                snapshot(self.records, task, self._identity(step, task, sp))
            except OSError as e:  # a snapshot is insurance: the training itself goes on
                print(f"experiment: could not keep {task['name']} (seed {task['seed']}) in flight in "
                      f"{inflight_dir(self.records, task)}: {e}", file=sys.stderr)

    def on(self, seed: int) -> bool:
        # the first seed's evaluation plots compare all its models in one call: it is not carried
        return self.records is not None and not (self.cfg.eval_plots and seed == self.cfg.first_seed)

    @staticmethod
    def eval_step(seed: int, name: str) -> str:
        """The state step of a row's test evaluation done when it finished."""
        return f"seed{seed}/eval/{name}"

    def keep(self, step: str, task: dict, sp: dict | None) -> None:
        """The finished training ``step`` into the partial seed; a row but the Base is evaluated on the
        test set now (``eval_step``) instead of at the seed's end."""
        if not self.on(task["seed"]) or sp is None:
            return
        result, evaluation = self.state.result(step), None
        if task["name"] != "base":
            estep = self.eval_step(task["seed"], task["name"])
            if not self.state.done(estep):
                out = Path(task["out"]).parent.parent / "eval" / task["name"]
                self.state.finish(estep, evaluate_models(single_test_corpus(sp), {task["name"]: result["model"]},
                                                         str(out), self.cfg.eval_batch_size, self.cfg.threads,
                                                         False, task["seed"]))
            evaluation = self.state.result(estep)
        keep(self.records, task, sp["val"], result, evaluation)
        shutil.rmtree(inflight_dir(self.records, task), ignore_errors=True)
        if task["name"] == "full-scratch" and not result.get("shared_from"):  # a taken one is kept where it was
            keep_scratch(self.records, task, sp["val"])

    def take(self, step: str, task: dict, sp: dict, progress: Progress) -> bool:
        """Finish ``step`` from the partial seed when it holds this very training; False: train it."""
        if not self.on(task["seed"]) or self.state.done(step):
            return False
        entry = take(self.records, task, sp["val"])
        if entry is None:
            epochs = resume_inflight(self.records, task, self._identity(step, task, sp))
            if epochs:
                progress.advance(0, f"seed {task['seed']}: {task['name']} resumes after epoch {epochs}, "
                                    f"carried from {inflight_dir(self.records, task)}")
            return False
        model = str(Path(task["out"]) / "model.pt") if task["name"] == "base" else None
        self.state.finish(step, {**entry["result"], "model": model, "carried_from": entry["path"]})
        if entry["evaluation"] is not None:
            self.state.finish(self.eval_step(task["seed"], task["name"]), entry["evaluation"])
        progress.advance(0, f"seed {task['seed']}: {task['name']} carried from {entry['path']}")
        return True

    def backfill(self, step: str, task: dict, sp: dict) -> None:
        """A training finished before carrying was on (a run resumed with a records directory), or
        carried by an older version of this module, is carried (again) now."""
        if self.on(task["seed"]) and self.state.done(step) and not self.state.result(step).get("carried_from") \
                and _version(carry_dir(self.records, task["seed"]) / f"{task['name']}.json") != CARRY_VERSION:
            self.keep(step, task, sp)


def _version(entry: Path) -> int | None:
    try:
        return json.loads(entry.read_text()).get("version")
    except (OSError, ValueError):
        return None


__all__ = ["Carrier", "carried_scratch", "carry_dir", "drop_carried", "inflight_dir", "keep", "keep_scratch",
           "resume_inflight", "scratch_dir", "snapshot", "take", "training_identity", "weights_digest"]
