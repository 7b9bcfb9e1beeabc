"""Alembic migrations of the catalogue (run by ``storage.catalogue.Catalogue.migrate``)."""
