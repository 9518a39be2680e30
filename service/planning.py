"""Serving merged models: an LRU cache of traced planners by model id, and `/plan` itself.

A plan for a cached model and a fresh reference touches neither the database nor the
blob store; the forward is batched with concurrent requests (service/plan_batcher.py).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence

import torch
from anyio import to_thread

from immp_core.checkpoints import load_checkpoint
from immp_core.export import traced_planner
from immp_core.planning import Scene
from service.fresh_cache import FreshCache
from service.model_names import resolve_model
from service.plan_batcher import PlanBatcher
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore

DEFAULT_CACHE_SIZE = 8
# A reference is followed at once after a write in this process, and within this long
# after one by another process (an alias moved through another replica).
REF_TTL_SECONDS = 1.0
MAX_CACHED_REFS = 1024


class ModelCache:
    """The most recently used models, each traced to TorchScript once (a model's weights
    never change)."""

    def __init__(self, capacity: int = DEFAULT_CACHE_SIZE) -> None:
        self.capacity = capacity
        self._models: OrderedDict[str, torch.jit.ScriptModule] = OrderedDict()
        self._lock = threading.Lock()
        # How often a model was built and traced from its blob (tests and metrics read it).
        self.loads = 0

    def cached(self, model_id: str) -> torch.jit.ScriptModule | None:
        with self._lock:
            if model_id in self._models:
                self._models.move_to_end(model_id)
                return self._models[model_id]
        return None

    def get(self, store: MetadataStore, blobs: BlobStore, model_id: str) -> torch.jit.ScriptModule:
        cached = self.cached(model_id)
        if cached is not None:
            return cached
        # Built outside the lock: a slow load must not hold up plans of cached models.
        record = store.get_model(model_id)
        checkpoint = store.get_checkpoint(record.checkpoint_id)
        model = traced_planner(load_checkpoint(blobs.get(checkpoint.blob_key)).build_model())
        with self._lock:
            self.loads += 1
            self._models[model_id] = model
            self._models.move_to_end(model_id)
            while len(self._models) > self.capacity:
                self._models.popitem(last=False)
        return model


class PlanService:
    """`/plan`: model references resolved through a fresh cache, planners built once."""

    def __init__(
        self,
        store: MetadataStore,
        blobs: BlobStore,
        models: ModelCache,
        on_forward: Callable[[int], None] | None = None,
        threads: int | None = None,
    ) -> None:
        self.store = store
        self.blobs = blobs
        self.models = models
        self.refs: FreshCache[str, str] = FreshCache(store, REF_TTL_SECONDS, MAX_CACHED_REFS)
        self.batcher = PlanBatcher(on_forward=on_forward, threads=threads)

    def _resolve(self, ref: str) -> str | None:
        return self.refs.load(ref, lambda: resolve_model(self.store, ref).id)

    async def plan(self, ref: str, scenes: Sequence[Scene]) -> tuple[str, list[list[list[float]]]]:
        """The model id `ref` names now, and its world-frame plans for `scenes`."""
        model_id = self.refs.get(ref) or await to_thread.run_sync(self._resolve, ref)
        assert model_id is not None  # resolve_model raises rather than returning nothing
        model = self.models.cached(model_id)
        if model is None:
            model = await to_thread.run_sync(self.models.get, self.store, self.blobs, model_id)
        plans = await self.batcher.plan(model_id, model, scenes)
        return model_id, plans.tolist()
