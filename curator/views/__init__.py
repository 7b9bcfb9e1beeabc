"""Curation views over a scoring run's latent vectors: scenario metadata for filters
(:mod:`~curator.views.scenario_meta`), the vectors themselves (:mod:`~curator.views.vectors`), 2-D
projections (:mod:`~curator.views.embeddings`), nearest-neighbour search
(:mod:`~curator.views.similarity`) and near-duplicate groups (:mod:`~curator.views.duplicates`).

Derived results are cached as files under ``<scores root>/run=<id>/derived/``, named by the score
snapshot's digest (score files are immutable: a new file gives a new digest, hence a new cache entry)."""
