"""The curation-view routers (issue 20), registered together by :func:`api.app.create_app`."""

from api.routers import duplicates, embeddings, similarity, tags, views

ROUTERS = [embeddings.router, similarity.router, duplicates.router, tags.router, views.router]
