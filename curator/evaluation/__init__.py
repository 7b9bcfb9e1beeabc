"""``curator evaluate``: the paper's comparison table for trained models and baselines.

Rows:
* every ``--model`` checkpoint (or run directory) is one row: its own K modes, mode probabilities
  and ``U_agent`` (``model.uncertainty``; Laplace heads give their aleatoric U);
* a run directory holding ``ensemble.json`` (``curator train --ensemble N``) is the **Deep
  Ensemble** row: the N members' N*K candidates clustered back to K modes, cluster variance = U
  (``model.sampling``);
* ``mc-dropout``: one **MC Dropout** row per single model (dropout on at inference, ``mc_passes``
  seeded passes, clustered like the ensemble);
* ``error-regression``: one **Error Regression** row per single model: an MLP on the model's frozen
  latent features predicting its error (``error_target``: minADE or wADE) fitted on ``train_data``,
  or, without it, by seeded 2-fold cross-fitting over the scenarios of ``data`` (each agent's
  uncertainty comes from the MLP fitted on the other half), ``model.error_regression``. Its
  predictions are the model's; only U differs;
* ``ensemble``: asks for the Deep Ensemble row; it requires an ensemble run directory among the
  models (an error otherwise).

Evaluated agents: scored (or focal) agents present at the last observed step with all future steps
valid; the same agents for every row. Columns: minADE, wADE, minFDE, wFDE, MR (REFERENCE 3;
best mode by FDE), minADE / wADE R-AUC of the row's U (random and oracle references in
metrics.json), ECE (15 bins), inference seconds per scenario, parameters. Timing: wall clock of the
model work (forward, uncertainty, clustering / MLP) on the same pre-built batches for every row,
after one untimed warm-up batch, with the torch thread count fixed for the whole run (recorded);
feature building and collation are shared by all rows and not timed.

All argument problems (missing paths, horizons that differ from the data, a corpus without
evaluable agents, a baseline without the models it needs, unknown names) raise
:class:`storage.errors.DataError` subclasses before any feature building or inference.

Outputs in ``out``: metrics.json, table.md, table.csv and PNG figures (``curator.plots``), written
to a staging folder first and moved in at the end (no half-written report).

Modules: ``request`` (:class:`EvaluationRequest` and its validation into a plan), ``inputs`` (model
specs, corpora, baseline names, errors), ``features`` (batches shared by all rows), ``inference`` (the
timed model work), ``rows`` (the table's rows), ``report`` (metrics, metrics.json / table.md /
table.csv, the staged write), ``figures`` (the PNGs), ``run`` (:func:`evaluate_request`).
:mod:`curator.evaluate` keeps the keyword-argument entry point :func:`curator.evaluate.evaluate`.
"""

from curator.evaluation.inputs import (
    BASELINES,
    EvaluationInputError,
    HorizonMismatchError,
    evaluable_mask,
    parse_baselines,
)
from curator.evaluation.request import EvaluationPlan, EvaluationRequest
from curator.evaluation.run import evaluate_request

__all__ = [
    "BASELINES",
    "EvaluationInputError",
    "EvaluationPlan",
    "EvaluationRequest",
    "HorizonMismatchError",
    "evaluable_mask",
    "evaluate_request",
    "parse_baselines",
]
