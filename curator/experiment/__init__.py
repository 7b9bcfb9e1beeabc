"""The importance-sampling experiment (the paper's Table II), end to end, resumable.

Protocol (REFERENCE 3, last bullets), for every seed ``s``:

1. **split**: the training pool (``data`` minus the held-out validation and test scenarios, which
   are fixed across seeds and never selected from) is permuted with ``s``; the first
   ``seed_fraction`` is the labelled *seed split*, the rest the *unlabelled pool*;
2. **base**: the evidential model is trained on the seed split (early stopping on validation);
3. **pool**: the unlabelled pool is written as shards and registered in the catalogue;
4. **score**: the Base scores the pool through the scoring pipeline (:func:`curator.score.score`)
   into the score store;
5. **select**: every strategy picks ``add_fraction`` x |training pool| scenarios through
   :func:`curator.select.select` (manifest stored in the catalogue and as JSON in ``out``);
6. **train**: the Base is trained further on seed split + selection (same epoch budget, early
   stopping), one model per strategy; **Full** trains on the whole training pool with the same
   budget, from scratch and from the Base (both rows are reported);
7. **eval**: every model on the held-out test set with :func:`curator.evaluate.evaluate`.

Then the report: mean +- std over seeds, a paired difference against Random with a 95 % t
confidence interval over the per-seed differences, learning curves, the behaviour mix of each
selection against the pool (when the data carry behaviour labels) and an investigation of why
uncertainty does (not) help (U-error rank correlation on the pool, near-duplicate picks,
redundancy of the corpus).

Every finished step is recorded in ``out/state.json`` (atomic writes); re-running with the same
``out`` and the same configuration skips the finished steps and resumes an interrupted training
from its ``last.pt``. ``should_cancel`` is polled between steps and epochs and raises
:class:`curator.score.Cancelled`.

Protocol v2 (docs/protocol-v2.md) is the same runner with ``budgets`` (a learning curve: one model
per strategy and budget, step names ``<strategy>+<percent>``), ``scenario="shift"`` (the seed split
drawn only from ``seed_locations``), the novelty strategies (the Base fits its latent density), the
plateau schedule with early stopping and, in the report, every row against Random at its budget,
label efficiency, error per stored byte and per-location / per-behaviour test error.

Modules: :mod:`.config` (the knobs and their validation), :mod:`.locations` (where a scenario was
recorded), :mod:`.splits` (who is in which set), :mod:`.training` (trainings in process or in worker
processes), :mod:`.runner` (the resumable steps), :mod:`.groups` (per-location / per-behaviour test
error), :mod:`.statistics`, :mod:`.efficiency` (label efficiency, error per byte),
:mod:`.investigation`, :mod:`.results` (``results.json``), :mod:`.report` and
:mod:`.report_sections` (tables, findings, plots, ``report.md``) and :mod:`.protocol_v2` (the full
runs' data and configurations).
"""

from curator.experiment.config import ExperimentConfig
from curator.experiment.report import findings, paired_markdown, summary_markdown, table_markdown, write_report
from curator.experiment.runner import run_importance_sampling
from curator.experiment.statistics import mean_std, paired_ci
from curator.score import Cancelled

__all__ = ["Cancelled", "ExperimentConfig", "findings", "mean_std", "paired_ci", "paired_markdown",
           "run_importance_sampling", "summary_markdown", "table_markdown", "write_report"]
