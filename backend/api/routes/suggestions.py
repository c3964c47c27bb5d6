"""Live suggestions with their evidence, the wizard's decisions, and the online-learning layer."""

from __future__ import annotations

import json
from collections.abc import Callable, Coroutine
from typing import Any, Literal

import anyio
import orjson
from fastapi import APIRouter, Request, Response, status
from fastapi.routing import APIRoute
from pydantic import BaseModel, Field

from backend.api.deps import ActorDep, DbDep
from backend.api.schemas import ErrorOut
from backend.db.session import session_scope
from backend.services import policy as service


class _OrjsonBodyRequest(Request):
    """A request whose JSON body orjson parses (a suggestion's ~11 kB of frames: json.loads
    was a tenth of the event loop's time per suggestion). What orjson refuses (NaN, which
    json.loads reads; malformed JSON) goes through json.loads, as before."""

    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = orjson.loads(body)
            except orjson.JSONDecodeError:
                self._json = json.loads(body)
        return self._json


class _OrjsonBodyRoute(APIRoute):
    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def handle(request: Request) -> Response:
            return await handler(_OrjsonBodyRequest(request.scope, request.receive))

        return handle


router = APIRouter(
    prefix="/api/v1/models/{model_id}", tags=["suggestions"], route_class=_OrjsonBodyRoute
)

ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorOut},
    409: {"model": ErrorOut},
    422: {"model": ErrorOut},
}


class ChildPhraseIn(BaseModel):
    text: str = Field(min_length=1, max_length=500)
    start: float | None = None
    end: float | None = None
    embedding: list[float] | None = Field(
        default=None, description="Unit vector, if the caller embedded it already."
    )


class ChildStateIn(BaseModel):
    """The participant's state since the previous robot action began (bundle frame layout)."""

    rate_hz: float = Field(default=20.0, gt=0, le=1000)
    frames: list[list[float | None] | None] = Field(
        default_factory=list,
        max_length=20_000,
        description="12-number frames (metres), null where lost.",
    )
    phrases: list[ChildPhraseIn] = Field(default_factory=list, max_length=200)
    start_s: float | None = None
    end_s: float | None = None

    def payload(self) -> dict[str, Any]:
        frames = [[None] * 12 if f is None else f for f in self.frames]
        for i, f in enumerate(frames):
            if len(f) != 12:
                from backend.learning.states import PolicyInputError

                raise PolicyInputError(f"child.frames[{i}]: expected 12 numbers, got {len(f)}")
        return {**self.model_dump(exclude={"frames"}), "frames": frames}


class SuggestRequest(BaseModel):
    skill: int = Field(description="The trial's target skill (a skill id of this model).")
    history: list[int] = Field(
        min_length=1,
        max_length=200,
        description="Behavior ids performed so far in the trial (starts with the S^D).",
    )
    child: ChildStateIn = Field(default_factory=ChildStateIn)
    live_session_id: int | None = None


class DecisionRequest(BaseModel):
    suggestion_id: str = Field(min_length=1, max_length=64)
    behavior: int | Literal["End"] | None = Field(
        default=None, description="The behavior performed; omit to accept the suggestion."
    )
    how: Literal["accept", "alternative", "search", "auto"] = "accept"
    supersedes: int | None = Field(default=None, description="The decision this one corrects.")


def _behavior_id(b: int | Literal["End"] | None) -> int | None:
    from backend.learning.states import END

    return END if b == "End" else b


# Suggestions computed at once. The work is CPU (the policy, then storing the suggestion) under
# one GIL: more threads at it only trade the GIL and SQLite's write lock back and forth and
# stretch every request; a short queue in front of a couple of threads keeps the tail short.
SUGGEST_SLOTS = 2


@router.post(
    "/suggest",
    response_model=dict[str, Any],
    responses=ERRORS,
    summary="Suggest the next behavior, with its neighbors and alternatives",
)
async def suggest(
    model_id: int, body: SuggestRequest, request: Request, actor: ActorDep
) -> Response:
    settings = request.app.state.settings
    registry = request.app.state.policies
    child = body.child.payload()

    def run() -> bytes:
        with session_scope(settings) as db:  # commits the stored suggestion, or rolls back
            return service.suggest(
                db,
                registry,
                model_id,
                skill=body.skill,
                history=body.history,
                child=child,
                actor=actor,
                live_session_id=body.live_session_id,
            )[1]

    # One worker-thread hop for the whole request (the event loop never runs the policy). The
    # body is the stored payload's JSON as is: validating and encoding the nested evidence
    # again (response_model only documents it) would cost as much as storing it.
    content = await anyio.to_thread.run_sync(run, limiter=_slots(request.app.state))
    return Response(content, media_type="application/json")


def _slots(state: Any) -> anyio.CapacityLimiter:
    limiter = getattr(state, "suggest_slots", None)
    if limiter is None:  # made on first use, inside the app's event loop
        limiter = state.suggest_slots = anyio.CapacityLimiter(SUGGEST_SLOTS)
    return limiter


@router.post(
    "/decisions",
    status_code=status.HTTP_201_CREATED,
    responses=ERRORS,
    summary="Accept or override a suggestion",
)
def decide(
    model_id: int, body: DecisionRequest, request: Request, db: DbDep, actor: ActorDep
) -> dict[str, Any]:
    out = service.decide(
        db,
        request.app.state.policies,
        model_id,
        suggestion_id=body.suggestion_id,
        behavior=_behavior_id(body.behavior),
        how=body.how,
        actor=actor,
        supersedes=body.supersedes,
    )
    db.commit()
    return out


@router.get("/decisions", responses=ERRORS, summary="Decisions on this model's suggestions")
def list_decisions(
    model_id: int, db: DbDep, live_session_id: int | None = None
) -> list[dict[str, Any]]:
    return service.list_decisions(db, model_id, live_session_id=live_session_id)


@router.get(
    "/online-entries",
    responses=ERRORS,
    summary="What was taught live (the online layer), with provenance",
)
def list_online_entries(model_id: int, db: DbDep) -> list[dict[str, Any]]:
    return service.list_online_entries(db, model_id)


@router.delete(
    "/online-entries/{entry_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    responses=ERRORS,
    summary="Undo an online entry",
)
def undo_online_entry(
    model_id: int, entry_id: str, request: Request, db: DbDep, actor: ActorDep
) -> None:
    service.undo_online_entry(db, request.app.state.policies, model_id, entry_id, actor=actor)
    db.commit()


@router.post(
    "/fold",
    status_code=status.HTTP_201_CREATED,
    responses=ERRORS,
    summary="Fold the online layer into a new model version",
)
def fold(model_id: int, request: Request, db: DbDep, actor: ActorDep) -> dict[str, int]:
    new_id = service.fold_online_entries(db, request.app.state.policies, model_id, actor=actor)
    db.commit()
    return {"model_id": new_id}


@router.get(
    "/behaviors/{behavior_id}/next-action",
    responses=ERRORS,
    summary="The action to perform for a behavior (typical, rotating)",
)
def next_action(model_id: int, behavior_id: int, request: Request, db: DbDep) -> dict[str, Any]:
    return service.action_to_perform(db, request.app.state.policies, model_id, behavior_id)
