"""Request and response bodies of the API (pydantic), and the translation of a validation failure into a
422 that names the field (Bad input and security).

Bodies arrive as JSON or msgpack and are parsed by :func:`vlndist.serve.app.read_body`, then validated here
with ``extra="forbid"`` and strict types (``"1.5"`` is not a number, ``true`` is not an int). Array-valued
features are checked for size and finiteness with numpy in :mod:`vlndist.serve.validation` (faster than
per-element validation, and the message still names the field and index)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import ApiError

MAX_INSTRUCTION_CHARS = 2000
MAX_ID_CHARS = 128
MAX_STEPS_CAP = 100
MAX_ROBOT_CANDIDATES = 64

Finite = Annotated[float, Field(allow_inf_nan=False)]
Ident = Annotated[str, Field(min_length=1, max_length=MAX_ID_CHARS)]
Space = Literal["tree", "panoramic"]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class NavigateRequest(_Body):
    """A whole episode run server-side on the loaded graph (greedy decisions)."""

    scan: Ident
    viewpoint: Ident = Field(description="the start viewpoint id")
    heading: Finite = Field(0.0, description="start heading in radians (0 faces +y, grows turning right)")
    instruction: str = Field(max_length=MAX_INSTRUCTION_CHARS)
    max_steps: int | None = Field(None, ge=1, le=MAX_STEPS_CAP, description="decision budget (default: the run's)")
    action_space: Space | None = Field(None, description="tree or panoramic (default: the run's)")


class RobotCandidate(_Body):
    id: Ident = Field(description="the client's name for the place this move leads to")
    heading: Finite = Field(description="heading of the move relative to the agent, radians")
    elevation: Finite = 0.0
    feature: list[float] = Field(description="the view feature of the move (feature_dim values)")


class RobotObservation(_Body):
    """An observation of a place the server does not know (a robot): the panorama and the moves."""

    pano: list[list[float]] | None = Field(None, description="36 views x feature_dim values (omitted: zeros)")
    candidates: list[RobotCandidate] = Field(max_length=MAX_ROBOT_CANDIDATES)


class ActRequest(_Body):
    """One decision. First call: ``instruction`` plus either ``scan``/``viewpoint`` (a graph the server knows)
    or ``observation`` (client features). Later calls: the ``state`` of the previous answer, and for client
    features the new ``observation`` and ``heading``; ``viewpoint`` may be sent to check the position."""

    state: str | None = None
    instruction: str | None = Field(None, max_length=MAX_INSTRUCTION_CHARS)
    scan: Ident | None = None
    viewpoint: Ident | None = None
    heading: Finite | None = None
    max_steps: int | None = Field(None, ge=1, le=MAX_STEPS_CAP)
    action_space: Space | None = None
    observation: RobotObservation | None = None


class Candidate(BaseModel):
    index: int
    viewpoint: str | None = Field(None, description="where the move leads (None for STOP)")
    via: str | None = Field(None, description="tree space: the viewpoint the move leaves from")
    stop: bool = False
    score: float | None = None
    probability: float


class ActResponse(BaseModel):
    action: int
    stop: bool
    candidate: Candidate
    walk: list[str] = Field(description="viewpoints to walk, from the current one (excluded) to the target")
    candidates: list[Candidate]
    probabilities: list[float]
    step: int
    done: bool
    state: str | None
    model: dict


class NavigateResponse(BaseModel):
    trajectory: list[str]
    stop_viewpoint: str
    decisions: list[dict]
    tree: list[dict]
    steps: int
    model: dict


def field_path(loc) -> str:
    """pydantic's ``("observation", "candidates", 2, "feature")`` -> ``observation.candidates[2].feature``."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "body"


def parse(model: type[BaseModel], data) -> BaseModel:
    """Validate a decoded body; a 422 naming the first bad field (and listing every one)."""
    if not isinstance(data, dict):
        raise ApiError(422, "validation", f"body: expected an object, got {type(data).__name__}", "body")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        errs = [{"field": field_path(x["loc"]), "message": x["msg"]} for x in e.errors(include_url=False, include_input=False)]
        first = errs[0]
        raise ApiError(422, "validation", f"{first['field']}: {first['message']}", first["field"], errs) from None
