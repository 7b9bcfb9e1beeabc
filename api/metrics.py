"""Prometheus metrics (``GET /metrics``): requests and latency by route template and status, and jobs by
status (read from the queue at scrape time). One registry per app, so several apps can share a process."""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily

BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


class _JobsCollector:
    def __init__(self, queue_fn):
        self.queue_fn = queue_fn

    def describe(self):
        yield GaugeMetricFamily("curator_jobs", "Jobs in the queue by status", labels=["status"])

    def collect(self):
        g = GaugeMetricFamily("curator_jobs", "Jobs in the queue by status", labels=["status"])
        q = self.queue_fn()
        if q is not None:
            try:
                for status, n in sorted(q.counts().items()):
                    g.add_metric([status], n)
            except Exception:  # a scrape must not fail because the database is busy
                pass
        yield g


class Metrics:
    def __init__(self, queue_fn=lambda: None):
        self.registry = CollectorRegistry(auto_describe=True)
        self.requests = Counter("curator_http_requests", "HTTP requests by route template and status",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("curator_http_request_duration_seconds", "Request latency by route template",
                                 ["method", "route", "status"], buckets=BUCKETS, registry=self.registry)
        self.registry.register(_JobsCollector(queue_fn))

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        s = str(status)
        self.requests.labels(method, route, s).inc()
        self.latency.labels(method, route, s).observe(seconds)


class MetricsMiddleware:
    """Times every HTTP request; the label is the matched route template (``/v1/jobs/{job_id}``), never
    the raw path (unbounded cardinality), or ``unmatched``."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        t0 = time.perf_counter()
        status = 500

        async def wrapped(msg):
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
            await send(msg)

        try:
            await self.app(scope, receive, wrapped)
        finally:
            route = scope.get("route")
            label = getattr(route, "path", None) or scope.get("curator.route_label") or "unmatched"
            self.metrics.observe(scope.get("method", ""), label, status, time.perf_counter() - t0)
