"""Prometheus request counts and latencies by route template and status, and how many
scenes each `/plan` forward carried (whether concurrent requests share forwards)."""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Histogram
from starlette.routing import BaseRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

UNMATCHED_ROUTE = "<unmatched>"
# Methods are labels as sent; any other (made-up) method shares one label, so a client
# cannot grow the series without bound.
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
OTHER_METHOD = "OTHER"


class RequestMetrics:
    """Metrics of one app; a registry per app keeps test apps from sharing counters."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "immp_http_requests",
            "HTTP requests answered",
            ("method", "route", "status"),
            registry=self.registry,
        )
        self.latency = Histogram(
            "immp_http_request_duration_seconds",
            "Time to answer an HTTP request",
            ("method", "route"),
            registry=self.registry,
        )
        self.plan_forward_scenes = Histogram(
            "immp_plan_forward_scenes",
            "Scenes planned together in one /plan forward (concurrent requests batched)",
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
            registry=self.registry,
        )


class MetricsMiddleware:
    """Times every HTTP request; labels use the route template, so ids do not explode them."""

    def __init__(self, app: ASGIApp, metrics: RequestMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        status = 500
        start = time.perf_counter()

        async def send_with_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_with_status)
        finally:
            route = scope.get("route")
            label = (
                route.path
                if isinstance(route, BaseRoute) and hasattr(route, "path")
                else (UNMATCHED_ROUTE)
            )
            method = scope["method"] if scope["method"] in KNOWN_METHODS else OTHER_METHOD
            self.metrics.requests.labels(method, label, str(status)).inc()
            self.metrics.latency.labels(method, label).observe(time.perf_counter() - start)
