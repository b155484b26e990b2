"""Request and response bodies of the API (pydantic), and the translation of a validation failure into a
422 that names the field (Bad input and security).

Bodies arrive as JSON or msgpack and are parsed by :func:`vlndist.serve.app.read_body`, then validated here
with ``extra="forbid"`` and strict types (``"1.5"`` is not a number, ``true`` is not an int). Array-valued
features are checked for size, finiteness and magnitude with numpy in :mod:`vlndist.serve.validation` (faster than
per-element validation, and the message still names the field and index)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from .errors import ApiError, invalid

MAX_INSTRUCTION_CHARS = 2000
MAX_ID_CHARS = 128
MAX_STEPS_CAP = 100
MAX_ROBOT_CANDIDATES = 64
PANO_VIEWS = 36
MAX_FEATURE_DIM = 4096  # a bound on client feature rows; the engine checks the model's exact size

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
    instruction: str = Field(min_length=1, max_length=MAX_INSTRUCTION_CHARS)
    max_steps: int | None = Field(None, ge=1, le=MAX_STEPS_CAP, description="decision budget (default: the run's)")
    action_space: Space | None = Field(None, description="tree or panoramic (default: the run's)")


class RobotCandidate(_Body):
    id: Ident = Field(description="the client's name for the place this move leads to")
    heading: Finite = Field(description="heading of the move relative to the agent, radians")
    elevation: Finite = 0.0
    feature: list[float] = Field(max_length=MAX_FEATURE_DIM,
                                 description="the view feature of the move (feature_dim values)")


class RobotObservation(_Body):
    """An observation of a place the server does not know (a robot): the panorama and the moves."""

    pano: list[Annotated[list[float], Field(max_length=MAX_FEATURE_DIM)]] | None = Field(
        None, max_length=PANO_VIEWS, description="36 views x feature_dim values (omitted: zeros)")
    candidates: list[RobotCandidate] = Field(max_length=MAX_ROBOT_CANDIDATES)


# The shapes of a /v1/act body: (name, fields it must send, fields it must not send (or sends as null),
# the message for a missing field, the message for a refused one). The engine holds a request to its shape (:func:`check_act_shape`) and the schema
# states the same rules as an ``anyOf``, so the two agree. (Whether a later call needs an ``observation``
# depends on the state's kind, which the schema cannot see.)
ACT_SHAPES = (
    ("a later call", ("state",), ("instruction", "scan", "action_space", "max_steps"),
     "required on a later call", "only on the first call: the state already holds it"),
    ("a first call on a served graph", ("instruction", "scan", "viewpoint"), ("state", "observation"),
     "required on the first call (or send an observation with features)", "not on the first call on a graph"),
    ("a first call with client features", ("instruction", "observation"), ("state", "scan"),
     "required on the first call", "not with an observation (client features run on the client's own graph)"),
)


def _act_shapes_schema(schema: dict) -> None:
    """ACT_SHAPES as JSON Schema: a sent field is present and not null; a refused one absent or null."""
    schema["anyOf"] = [{"title": name, "required": list(need),
                        "properties": {**{f: {"not": {"type": "null"}} for f in need},
                                       **{f: {"type": "null"} for f in banned}}}
                       for name, need, banned, _, _ in ACT_SHAPES]


def check_act_shape(req: "ActRequest", later: bool) -> None:
    """422 naming the first field of ``req`` that breaks its shape: a later call (``later``: the engine has
    the state's payload, so ``state`` itself is not looked at), else a first call with an ``observation``
    (client features) or without (a served graph)."""
    _, need, banned, need_msg, banned_msg = ACT_SHAPES[0 if later else 2 if req.observation is not None else 1]
    for name in need:
        if name != "state" and getattr(req, name) is None:
            raise invalid(name, "required on the first call" if name == "instruction" else need_msg)
    for name in banned:
        if name != "state" and getattr(req, name) is not None:
            raise invalid(name, banned_msg)


class ActRequest(_Body):
    """One decision. First call: ``instruction`` plus either ``scan``/``viewpoint`` (a graph the server knows)
    or ``observation`` (client features). Later calls: the ``state`` of the previous answer, and for client
    features the new ``observation`` and ``heading``; ``viewpoint`` may be sent to check the position."""

    model_config = ConfigDict(json_schema_extra=_act_shapes_schema)

    state: str | None = None
    instruction: str | None = Field(None, min_length=1, max_length=MAX_INSTRUCTION_CHARS)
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
