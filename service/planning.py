"""Serving merged models: an LRU cache of built planners by model id, and `/plan` itself."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence

from immp_core.checkpoints import load_checkpoint
from immp_core.models.base import Planner
from immp_core.planning import Scene, plan_world
from service.model_names import resolve_model
from service.stores.blobs import BlobStore
from service.stores.metadata import MetadataStore

DEFAULT_CACHE_SIZE = 8


class ModelCache:
    """Built planners of the most recently used models (a model's weights never change)."""

    def __init__(self, capacity: int = DEFAULT_CACHE_SIZE) -> None:
        self.capacity = capacity
        self._models: OrderedDict[str, Planner] = OrderedDict()
        self._lock = threading.Lock()
        self.loads = 0  # how often a model was built from its blob (tests and metrics read it)

    def get(self, store: MetadataStore, blobs: BlobStore, model_id: str) -> Planner:
        with self._lock:
            if model_id in self._models:
                self._models.move_to_end(model_id)
                return self._models[model_id]
        # Built outside the lock: a slow load must not hold up plans of cached models.
        record = store.get_model(model_id)
        checkpoint = store.get_checkpoint(record.checkpoint_id)
        model = load_checkpoint(blobs.get(checkpoint.blob_key)).build_model()
        with self._lock:
            self.loads += 1
            self._models[model_id] = model
            self._models.move_to_end(model_id)
            while len(self._models) > self.capacity:
                self._models.popitem(last=False)
        return model


def plan(
    store: MetadataStore,
    blobs: BlobStore,
    cache: ModelCache,
    model_ref: str,
    scenes: Sequence[Scene],
) -> tuple[str, list[list[list[float]]]]:
    """The model id `model_ref` names now, and its world-frame plans for `scenes`.

    An alias is resolved on every request (it may have moved); the cache is keyed by id.
    """
    model_id = resolve_model(store, model_ref).id
    model = cache.get(store, blobs, model_id)
    return model_id, plan_world(model, scenes).tolist()
