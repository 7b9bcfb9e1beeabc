"""Job-queue fixtures: every queue test runs against SQLite and a real PostgreSQL."""

from tests.storage.conftest import catalogue, catalogue_url  # noqa: F401  (re-exported fixtures)
