"""The curation-view routers (issue 20), registered together by :func:`api.app.create_app`."""

from api.routers import embeddings, similarity

ROUTERS = [embeddings.router, similarity.router]
