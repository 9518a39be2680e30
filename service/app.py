"""The app factory: settings in, a FastAPI app with its stores, handlers and routes out."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from service import lifecycle
from service.auth import known_tokens
from service.auth_gate import AuthGateMiddleware
from service.body_limit import BodyLimitMiddleware
from service.docs import install_offline_docs
from service.jobs.executor import executor_for_settings
from service.metrics import MetricsMiddleware, RequestMetrics
from service.openapi import document_problems, install_problem_schema
from service.plan_fast_path import PlanFastPath
from service.planning import ModelCache, PlanService
from service.problems import install_problem_handlers
from service.routes import (
    admin,
    admin_page,
    checkpoints,
    datasets,
    discovery,
    health,
    jobs,
    model_names,
    models,
    plan,
    tokens,
)
from service.settings import Settings
from service.stores.blobs import blob_store_for_url
from service.stores.metadata import metadata_store_for_url

DESCRIPTION = """
Every API route needs `Authorization: Bearer TOKEN` (`immp token create [--admin]`);
`/admin/*` needs an admin token. `/livez`, `/readyz`, `/metrics` and these docs are open.
Errors are `application/problem+json` (RFC 9457) with a stable `code`; lists are
keyset-paginated (`limit`, `cursor` -> `next_cursor`).
"""
# Multipart framing and the small form fields ride on top of the file itself.
FORM_OVERHEAD_BYTES = 1024 * 1024


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the service; nothing touches the database until startup (lifespan)."""
    settings = settings or Settings()
    metadata_store = metadata_store_for_url(settings.db_url)
    blob_store = blob_store_for_url(settings.blobs_url)
    executor = executor_for_settings(settings, metadata_store, blob_store)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        lifecycle.start(settings, metadata_store, blob_store)
        executor.start()
        yield
        executor.shutdown()
        app.state.plan_service.batcher.close()

    app = FastAPI(
        title="IMMP Zoo",
        summary="Checkpoint registry, target uploads and learned merging of motion planners",
        description=DESCRIPTION,
        version="0.1.0",
        lifespan=lifespan,
        # Both default pages load scripts from a CDN; /docs is served locally instead.
        docs_url=None,
        redoc_url=None,
    )
    install_offline_docs(app)
    app.state.settings = settings
    app.state.metadata_store = metadata_store
    app.state.blob_store = blob_store
    app.state.executor = executor
    app.state.model_cache = ModelCache()
    app.state.request_metrics = RequestMetrics()
    app.state.plan_service = PlanService(
        metadata_store,
        blob_store,
        app.state.model_cache,
        on_forward=app.state.request_metrics.plan_forward_scenes.observe,
        threads=settings.plan_threads,
    )
    app.state.known_tokens = known_tokens(metadata_store)
    # Added last is outermost: metrics also count the 413s of the body limit, and a body
    # is limited (and its token checked) before any of it is read, also on /plan's fast path.
    app.add_middleware(PlanFastPath, service=app.state.plan_service)
    app.add_middleware(
        BodyLimitMiddleware,
        max_form_bytes=settings.max_upload_bytes + FORM_OVERHEAD_BYTES,
        max_other_bytes=settings.max_json_body_bytes,
        timeout_seconds=settings.body_timeout_seconds,
    )
    app.add_middleware(AuthGateMiddleware, store=metadata_store, known=app.state.known_tokens)
    app.add_middleware(MetricsMiddleware, metrics=app.state.request_metrics)
    install_problem_handlers(app)
    # Routes are matched in order: `/plan`, the hot path, is tried first.
    routers = (
        plan,
        health,
        checkpoints,
        datasets,
        discovery,
        admin,
        tokens,
        admin_page,
        jobs,
        models,
        model_names,
    )
    for module in routers:
        document_problems(module.router)
        app.include_router(module.router)
    install_problem_schema(app)
    return app
