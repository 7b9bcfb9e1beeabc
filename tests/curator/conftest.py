"""Catalogue fixtures for curator tests (SQLite and PostgreSQL; see tests/storage/conftest.py)."""

from tests.storage.conftest import catalogue, catalogue_url  # noqa: F401  (re-exported fixtures)
