"""`POST /plan`: world-frame histories in, world-frame 12-step plans out.

The declared route: its schema is the docs, and it gives every refusal (422 with its
field path, 401, 404, ...). A well-formed request is answered before the framework's
layers by service/plan_fast_path.py, with the same models and the same `answer`.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, ConfigDict, Field, StrictFloat

from immp_core import MAX_COORDINATE, OBS_STEPS
from immp_core.planning import Scene
from service import planning
from service.deps import UserToken
from service.openapi import problems

PLAN_PATH = "/plan"
MAX_SCENES = 256
MAX_NEIGHBORS = 64
MAX_MODEL_REF = 128

# [x, y] in metres, or null for a missing point; booleans are not numbers here.
Coordinate = Annotated[StrictFloat, Field(ge=-MAX_COORDINATE, le=MAX_COORDINATE)]
Point = Annotated[list[Coordinate], Field(min_length=2, max_length=2)] | None
History = Annotated[list[Point], Field(min_length=OBS_STEPS, max_length=OBS_STEPS)]


class NeighborIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    history: History


class SceneIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    ego_history: History = Field(
        description="8 points, oldest first, 0.4 s apart; the last one present"
    )
    neighbors: list[NeighborIn] = Field(default_factory=list, max_length=MAX_NEIGHBORS)


class PlanIn(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    model_id: str = Field(
        min_length=1,
        max_length=MAX_MODEL_REF,
        description="a model id, or `name@version`, `name@alias` or `name@latest`",
    )
    scenes: list[SceneIn] = Field(min_length=1, max_length=MAX_SCENES)


class PlanOut(BaseModel):
    model_id: str = Field(description="the id of the model that planned (a reference resolved)")
    plans: list[list[list[float]]] = Field(
        description="per scene 12 world-frame [x, y], 0.4 s apart"
    )


async def get_plan_service(request: Request) -> planning.PlanService:
    service: planning.PlanService = request.app.state.plan_service
    return service


PlanServiceDep = Annotated[planning.PlanService, Depends(get_plan_service)]


async def answer(body: PlanIn, service: planning.PlanService) -> PlanOut:
    scenes = [
        Scene(scene.ego_history, [neighbor.history for neighbor in scene.neighbors])
        for scene in body.scenes
    ]
    model_id, plans = await service.plan(body.model_id, scenes)
    return PlanOut(model_id=model_id, plans=plans)


router = APIRouter(tags=["plan"])


@router.post(PLAN_PATH, responses=problems(404))
async def plan(body: PlanIn, service: PlanServiceDep, _token: UserToken) -> PlanOut:
    """Plan for every scene with a merged model (cached after its first use)."""
    return await answer(body, service)
