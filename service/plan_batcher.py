"""Concurrent `/plan` requests for one model, planned together in one forward.

Requests that arrive while a forward runs wait for it and then go through the next
forward together (up to MAX_BATCH_SCENES scenes): one client pays no waiting time, many
clients share forwards. Each request's scenes are checked and moved into their ego
frames on their own, so a bad scene fails its own request only, and a scene's plan is
the one it gets when planned alone. A forward of many scenes runs on one worker thread,
so the event loop goes on reading the requests that will share the next one. A lone
small request (at most INLINE_MAX_SCENES scenes, nothing else waiting, no forward
running) is planned on the event loop itself: its forward takes about a millisecond, and
the two thread hand-overs it saves cost a third of that again. Either way at most one
forward runs at a time, so concurrent requests never oversubscribe the torch threads.
The forward is the model's TorchScript trace (immp_core/export.py), which plans exactly
as the model does (tests/test_export.py) at a fraction of the per-forward cost.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from immp_core.export import world_frame_inputs
from immp_core.planning import (
    Scene,
    SceneArrays,
    SceneError,
    concat_scene_arrays,
    finite_plans,
    scene_arrays,
)

MAX_BATCH_SCENES = 256
INLINE_MAX_SCENES = 8

Outcome = np.ndarray | Exception


def plan_requests(
    model: torch.jit.ScriptModule, requests: Sequence[Sequence[Scene]]
) -> list[Outcome]:
    """Per request its (S, 12, 2) world-frame plans, or the SceneError that refused it."""
    outcomes: dict[int, Outcome] = {}
    prepared: list[tuple[int, SceneArrays]] = []
    for index, scenes in enumerate(requests):
        try:
            prepared.append((index, scene_arrays(scenes)))
        except SceneError as error:
            outcomes[index] = error
    if prepared:
        # One forward for every checked scene: each scene is moved into its own ego frame
        # inside the trace, exactly as when it is planned alone.
        with torch.inference_mode():
            plans = model(*world_frame_inputs(concat_scene_arrays([a for _, a in prepared])))
        plans_array = plans.numpy()
        start = 0
        for index, arrays in prepared:
            stop = start + len(arrays)
            try:
                outcomes[index] = finite_plans(plans_array[start:stop])
            except SceneError as error:
                outcomes[index] = error
            start = stop
    return [outcomes[index] for index in range(len(requests))]


class PlanBatcher:
    def __init__(
        self,
        max_batch_scenes: int = MAX_BATCH_SCENES,
        on_forward: Callable[[int], None] | None = None,
        threads: int | None = None,
    ) -> None:
        """`threads`: torch's intra-op threads of the forwards, set in each thread that runs
        one before its first (the worker thread and the event loop's); None leaves torch's
        setting as it is."""
        self.max_batch_scenes = max_batch_scenes
        self.on_forward = on_forward  # told the scene count of every forward (/metrics)
        self.forwards = 0  # how many forwards ran (tests read it)
        self.threads = threads
        self._worker = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="plan-forward", initializer=self._set_torch_threads
        )
        self._waiting: dict[str, list[tuple[Sequence[Scene], asyncio.Future[np.ndarray]]]] = {}
        self._drains: dict[str, asyncio.Task[None]] = {}
        self._on_worker = 0  # forwards running on the worker thread now
        self._loop_threads_set = False

    def _set_torch_threads(self) -> None:
        if self.threads is not None:
            torch.set_num_threads(self.threads)

    async def plan(
        self, model_id: str, model: torch.jit.ScriptModule, scenes: Sequence[Scene]
    ) -> np.ndarray:
        """The world-frame plans of `scenes`; raises the SceneError of a bad scene."""
        done: asyncio.Future[np.ndarray] = asyncio.get_running_loop().create_future()
        self._waiting.setdefault(model_id, []).append((scenes, done))
        if model_id not in self._drains:
            self._drains[model_id] = asyncio.create_task(self._drain(model_id, model))
        return await done

    async def _drain(self, model_id: str, model: torch.jit.ScriptModule) -> None:
        loop = asyncio.get_running_loop()
        try:
            while waiting := self._waiting.pop(model_id, None):
                taken, scenes = 0, 0
                while taken < len(waiting) and (
                    taken == 0 or scenes + len(waiting[taken][0]) <= self.max_batch_scenes
                ):
                    scenes += len(waiting[taken][0])
                    taken += 1
                batch, rest = waiting[:taken], waiting[taken:]
                if rest:
                    self._waiting[model_id] = rest + self._waiting.get(model_id, [])
                requests = [request for request, _ in batch]
                try:
                    # Nothing else waits (`rest` went back into `_waiting`) or runs.
                    if (
                        len(batch) == 1
                        and scenes <= INLINE_MAX_SCENES
                        and not (self._on_worker or self._waiting)
                    ):
                        outcomes = self._plan_on_loop(model, requests)
                    else:
                        self._on_worker += 1
                        try:
                            outcomes = await loop.run_in_executor(
                                self._worker, plan_requests, model, requests
                            )
                        finally:
                            self._on_worker -= 1
                except Exception as error:  # a model that fails fails the requests it had
                    outcomes = [error] * len(batch)
                self.forwards += 1
                if self.on_forward is not None:
                    self.on_forward(scenes)
                for (_, done), outcome in zip(batch, outcomes, strict=True):
                    if done.done():  # the client went away
                        continue
                    if isinstance(outcome, Exception):
                        done.set_exception(outcome)
                    else:
                        done.set_result(outcome)
        finally:
            del self._drains[model_id]

    def _plan_on_loop(
        self, model: torch.jit.ScriptModule, requests: Sequence[Sequence[Scene]]
    ) -> list[Outcome]:
        if not self._loop_threads_set:
            self._set_torch_threads()
            self._loop_threads_set = True
        return plan_requests(model, requests)

    def close(self) -> None:
        self._worker.shutdown(wait=False, cancel_futures=True)
