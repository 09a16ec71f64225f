"""The HTTP contract as pydantic models: what /docs and /openapi.json show.

Response bodies are returned through FastAPI's `response_model`. Request bodies of the routes
that parse their own body (`POST /assess` and the stream routes read multipart forms and JSON
with service/intake.py's checks and error messages) are described by the `*JSON` and `*Form`
models below, used only for the OpenAPI schema (`request_body`, `request_schemas`): the schema
of `options` is the `Options` model's own (service/trajectory.py), so the docs cannot drift from
what the API accepts.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, Json, JsonValue
from pydantic.config import JsonDict
from pydantic.json_schema import models_json_schema

from service.trajectory import Options

Status = Literal["open", "queued", "running", "done", "invalid", "failed"]


class Accepted(BaseModel):
    id: str
    status: Literal["queued"]
    num_frames: int
    num_actions: int
    num_segments: int


class StreamState(BaseModel):
    id: str
    status: Literal["open", "running"]
    num_frames: int
    num_actions: int
    num_segments: int = Field(description="Segments known so far (all of them once closed).")


class SegmentOut(BaseModel):
    index: int
    frame_start: int = Field(description="First frame of the segment (inclusive).")
    frame_end: int = Field(description="Last frame of the segment (inclusive); shared with the next segment.")
    status: Literal["queued", "running", "done", "failed"]
    summary: str | None = None
    latency_s: float | None = Field(None, description="Seconds of the segment's VLM call (0 when cached).")
    cached: bool | None = Field(None, description="The summary came from the answer cache (no VLM call).")
    error: str | None = None
    image_bytes: int | None = Field(None, description="Bytes of the composite sent to the VLM (once it is built).")
    frames_shown: int | None = Field(
        None, description="Frames the composite shows (fewer than the segment's with `frame_selection: changed`)."
    )


class Stage2Out(BaseModel):
    response: str = Field(description="The raw Stage-2 answer (kept as is when it is invalid).")
    latency_s: float
    cached: bool = False
    responses: list[str] | None = Field(None, description="With `samples` k > 1: all k raw answers, in order.")


class LocalisationOut(BaseModel):
    segment: int | None = Field(description="The 0-based segment that first went wrong; null for `none` or invalid.")
    response: str = Field(description="The raw answer.")
    valid: bool = Field(description="The answer was exactly one segment number 1..K or `none`.")


class AssessmentOut(BaseModel):
    id: str
    status: Status
    score: int | None = Field(None, description="0-3, set only when status is done.")
    segments: list[SegmentOut]
    stage2: Stage2Out | None = None
    error: str | None = None
    provider: str | None = None
    model: str | None = None
    prompt_version: str | None = None
    prompt_variant: str = Field("paper", description="The prompt templates used (options.prompt_variant).")
    instruction: str
    num_frames: int
    num_actions: int
    options: dict[str, Any]
    metadata: Any = None
    created_at: str
    finished_at: str | None = None
    votes: list[int | None] | None = Field(None, description="`samples`: the k votes, each 0-3 or null (invalid).")
    agreement: float | None = Field(None, description="`samples`: the share of the k votes equal to `score`.")
    distribution: dict[str, float] | None = Field(
        None, description='`distribution`: {"0": p0, ..., "3": p3}, the digits\' renormalised probabilities.'
    )
    distribution_error: str | None = Field(None, description="`distribution`: why there is none.")
    expected_score: float | None = Field(None, description="`distribution`: the sum of d x p_d.")
    progress: list[int | None] | None = Field(
        None, description="`progress`: the score of segments 1..k for k = 1..K (null: invalid); grows while running."
    )
    localisation: LocalisationOut | None = Field(None, description="`explain`: which segment first went wrong.")
    influence: list[int | None] | None = Field(
        None, description="`influence`: score minus the score without segment k (null: that answer was invalid)."
    )


class ErrorOut(BaseModel):
    detail: str = Field(description="What is wrong and how to fix it.")


class CompareIn(BaseModel):
    model_config = ConfigDict(extra="forbid")

    a: str = Field(description="Id of the first assessment (shown to the VLM as agent A).")
    b: str = Field(description="Id of the second assessment (agent B); same instruction as `a`.")
    metadata: Any = Field(None, description="Any JSON, echoed back in the result.")


class CompareAccepted(BaseModel):
    id: str
    status: Literal["queued"]
    a: str
    b: str


class ComparisonOut(BaseModel):
    id: str
    status: Literal["queued", "running", "done", "invalid", "failed"]
    preferred: Literal["a", "b"] | None = Field(None, description="Set only when status is done.")
    a: str
    b: str
    response: str | None = Field(None, description="The raw VLM answer (kept as is when it is invalid).")
    latency_s: float | None = Field(None, description="Seconds of the comparison's VLM call.")
    error: str | None = None
    provider: str | None = None
    model: str | None = None
    prompt_version: str | None = None
    instruction: str
    metadata: Any = None
    created_at: str
    finished_at: str | None = None


# --- request bodies (schema only: the routes parse them with service/intake.py) ----------------

# Two 8x8 PNGs (red, then green), so the examples are real requests the API accepts.
EXAMPLE_PNGS: list[JsonValue] = [
    "iVBORw0KGgoAAAANSUhEUgAAAAgAAAAICAIAAABLbSncAAAAFUlEQVR42mM8ISfHgA0wMeAAg1MCANDKARQfGKMRAAAAAElFTkSuQmCC",
    "iVBORw0KGgoAAAANSUhEUgAAAAgAAAAICAIAAABLbSncAAAAFUlEQVR42mOUOyHHgA0wMeAAg1MCANAgARQp/SkaAAAAAElFTkSuQmCC",
]
_BASE64_IMAGES: JsonDict = {"items": {"type": "string", "format": "byte"}}


def _form_fields(schema: JsonDict) -> None:
    """A form field is sent or left out, never null: its schema names its type alone (an
    optional field's `anyOf: [type, null]` becomes the type, and the null default goes)."""
    properties = schema["properties"]
    assert isinstance(properties, dict)
    for prop in properties.values():
        assert isinstance(prop, dict)
        prop.pop("default", None)
        branches = prop.get("anyOf")
        if isinstance(branches, list) and {"type": "null"} in branches:
            types = [b for b in branches if b != {"type": "null"}]
            if len(types) == 1 and isinstance(types[0], dict):
                del prop["anyOf"]
                prop.update(types[0])


_FORM = ConfigDict(extra="forbid", json_schema_extra=_form_fields)
_OPTIONS_TEXT = "An `Options` object, as JSON text."
_ACTIONS_TEXT = "The executed actions, as a JSON array of action names."


class AssessJSON(BaseModel):
    """`POST /assess` with `Content-Type: application/json`: frames as base64 strings."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "instruction": "go to the red ball",
                    "actions": ["MoveAhead"],
                    "frames": EXAMPLE_PNGS,
                    "options": {"segment_length": 10, "cache": True},
                }
            ]
        },
    )

    instruction: str = Field(description="The task the agent was given.")
    actions: list[str] = Field(description="The executed actions a_0..a_{T-1}.")
    frames: list[str] = Field(description="T+1 base64 PNG or JPEG images I_0..I_T.", json_schema_extra=_BASE64_IMAGES)
    options: Options | None = None


class AssessForm(BaseModel):
    """`POST /assess` as `multipart/form-data`: exactly one of `frames`, `video`, `trajectory`."""

    model_config = _FORM

    instruction: str | None = Field(
        None,
        description="The task (may come from the .npz instead).",
        examples=["pick up the red ball, then open the door"],
    )
    actions: str | None = Field(
        None, description=_ACTIONS_TEXT + " (May come from the .npz instead.)", examples=['["MoveAhead","Pickup"]']
    )
    frames: list[bytes] | None = Field(
        None, description="One PNG/JPEG file part per frame, in order (T+1 for T actions)."
    )
    video: bytes | None = Field(None, description="One video; every decoded frame is one I_t.")
    trajectory: bytes | None = Field(
        None, description=".npz with frames uint8 [T+1,H,W,3], actions [T] str, optional instruction."
    )
    options: Json[Options] | None = Field(
        None,
        description=_OPTIONS_TEXT,
        examples=['{"segment_length": 10, "use_actions": true, "use_timesteps": true, "metadata": {"run": "demo"}}'],
    )


class StreamOpenJSON(BaseModel):
    """`POST /assess/stream` with a JSON body."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"instruction": "go to the red ball", "options": {"segment_length": 10}}]},
    )

    instruction: str = Field(description="The task the agent was given.")
    options: Options | None = None


class StreamOpenForm(BaseModel):
    """`POST /assess/stream` as a form."""

    model_config = _FORM

    instruction: str = Field(description="The task the agent was given.", examples=["go to the red ball"])
    options: Json[Options] | None = Field(None, description=_OPTIONS_TEXT, examples=['{"segment_length": 10}'])


class StepsJSON(BaseModel):
    """`POST /assess/{id}/steps` with a JSON body."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"frames": EXAMPLE_PNGS, "actions": ["MoveAhead"]}]}
    )

    frames: list[str] = Field(description="Base64 PNG or JPEG images, in order.", json_schema_extra=_BASE64_IMAGES)
    actions: list[str] = Field(
        [], description="The actions before these frames (the first append: one fewer than frames)."
    )


class StepsForm(BaseModel):
    """`POST /assess/{id}/steps` as `multipart/form-data`."""

    model_config = _FORM

    frames: list[bytes] = Field(description="One PNG/JPEG file part per frame, in order.")
    actions: str | None = Field(None, description=_ACTIONS_TEXT, examples=['["MoveAhead"]'])


REQUEST_MODELS: tuple[type[BaseModel], ...] = (
    AssessJSON,
    AssessForm,
    StreamOpenJSON,
    StreamOpenForm,
    StepsJSON,
    StepsForm,
)
_REF = "#/components/schemas/{model}"


def request_body(json_model: type[BaseModel], form_model: type[BaseModel]) -> dict:
    """The `openapi_extra` of a route that parses its own JSON or multipart body."""
    return {
        "requestBody": {
            "required": True,
            "content": {
                "multipart/form-data": {"schema": {"$ref": _REF.format(model=form_model.__name__)}},
                "application/json": {"schema": {"$ref": _REF.format(model=json_model.__name__)}},
            },
        }
    }


def request_schemas() -> dict[str, dict]:
    """The JSON schemas of REQUEST_MODELS and the models they name (Options), for components/schemas."""
    _, top = models_json_schema([(m, "validation") for m in REQUEST_MODELS], ref_template=_REF)
    return top["$defs"]
