"""The OpenAPI document's request bodies come from the pydantic models the API parses with, and
every example it shows is a request the API's own parsing accepts. In-process, no Redis."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from alva.settings import Settings
from service.app import create_app
from service.errors import DecodeBusy, NotFound, TooManyStreams
from service.intake import FORM_FIELDS, JSON_FIELDS, from_json
from service.schemas import AssessForm, AssessJSON, StepsForm, StepsJSON, StreamOpenForm, StreamOpenJSON
from service.trajectory import Options, parse_options

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = Settings(redis_url="redis://127.0.0.1:1")  # never reached: only the schema is read


@pytest.fixture(scope="module")
def openapi() -> dict:
    return create_app(SETTINGS).openapi()


def _resolve(doc: dict, schema: dict) -> dict:
    while "$ref" in schema:
        schema = doc["components"]["schemas"][schema["$ref"].rsplit("/", 1)[-1]]
    return schema


def _body(doc: dict, path: str, media: str) -> dict:
    return _resolve(doc, doc["paths"][path]["post"]["requestBody"]["content"][media]["schema"])


def _options_schema(doc: dict, body: dict) -> dict:
    """The `options` property of a body, JSON (an object) or multipart (JSON text of one)."""
    variants = body["properties"]["options"].get("anyOf", [body["properties"]["options"]])
    for variant in variants:
        if variant.get("type") == "null":
            continue
        return _resolve(doc, variant.get("contentSchema", variant))
    raise AssertionError(f"no options schema in {body}")


ROUTES = [
    ("/assess", AssessJSON, AssessForm),
    ("/assess/stream", StreamOpenJSON, StreamOpenForm),
    ("/assess/{assessment_id}/steps", StepsJSON, StepsForm),
]


@pytest.mark.parametrize(("path", "json_model", "form_model"), ROUTES)
def test_the_request_bodies_are_the_models(openapi, path, json_model, form_model):
    for media, model in (("application/json", json_model), ("multipart/form-data", form_model)):
        body = _body(openapi, path, media)
        assert set(body["properties"]) == set(model.model_fields), (path, media)
        assert body["additionalProperties"] is False  # the API refuses unknown fields


def test_the_assess_bodies_name_the_fields_the_parsers_accept(openapi):
    assert set(_body(openapi, "/assess", "application/json")["properties"]) == JSON_FIELDS
    assert set(_body(openapi, "/assess", "multipart/form-data")["properties"]) == FORM_FIELDS
    assert set(_body(openapi, "/assess", "application/json")["required"]) == {"instruction", "actions", "frames"}


@pytest.mark.parametrize("media", ["application/json", "multipart/form-data"])
def test_the_options_schema_is_the_options_model(openapi, media):
    # The drift that forbade `cache`: the documented options are exactly the model's fields.
    for path in ("/assess", "/assess/stream"):
        options = _options_schema(openapi, _body(openapi, path, media))
        assert set(options["properties"]) == set(Options.model_fields) and "cache" in options["properties"]
        assert options["additionalProperties"] is False
        assert options["properties"]["scene"]["enum"] == list(Options.model_fields["scene"].annotation.__args__)


def _examples(node, trail=()):
    """Every (trail, example) anywhere under `node`: `example` values and `examples` lists."""
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "example":
                yield trail, value
            elif key == "examples" and isinstance(value, list):
                for item in value:
                    yield trail, item
            else:
                yield from _examples(value, (*trail, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _examples(value, (*trail, i))


def test_every_example_in_the_docs_is_accepted(openapi):
    schemas = openapi["components"]["schemas"]
    seen = 0
    for name, model in [("AssessJSON", AssessJSON), ("StreamOpenJSON", StreamOpenJSON), ("StepsJSON", StepsJSON)]:
        for _, example in _examples(schemas[name]):
            if isinstance(example, dict):  # a whole body
                model.model_validate(example)
                seen += 1
                if name == "AssessJSON":  # through the API's own parser, frames decoded
                    trajectory = from_json(json.dumps(example).encode(), SETTINGS)
                    assert len(trajectory.frames) == len(example["frames"]) and trajectory.options.cache is True
    for name in ("AssessForm", "StreamOpenForm", "StepsForm"):
        for trail, example in _examples(schemas[name]["properties"]):
            field = trail[0]
            if field == "options":
                assert parse_options(example, SETTINGS) == Options.model_validate_json(example).model_copy(
                    update={
                        "segment_length": Options.model_validate_json(example).segment_length
                        or SETTINGS.default_segment_length
                    }
                )
            elif field == "actions":
                assert isinstance(json.loads(example), list)
            else:
                assert isinstance(example, str) and example
            seen += 1
    readme = (ROOT / "README.md").read_text()
    for text in re.findall(r"-F options='([^']*)'", readme):  # the README's curl example too
        parse_options(text, SETTINGS)
        seen += 1
    assert seen >= 8


def test_a_malformed_id_is_a_404_that_says_what_an_id_is():
    with TestClient(create_app(SETTINGS)) as client:
        for path in ("/assess/xyz", "/assess/xyz/segments/0/image", "/compare/" + "G" * 32):
            r = client.get(path)
            assert r.status_code == 404, path
            assert "32 hex digits" in r.json()["detail"]
        r = client.post("/assess/not-an-id/close")
        assert r.status_code == 404 and "32 hex digits" in r.json()["detail"]
        r = client.get(f"/assess/{'0' * 32}/segments/-1/image")
        assert r.status_code == 422 and "index" in r.json()["detail"]


@pytest.mark.parametrize(
    ("error", "status", "retry_after"),
    [
        (TooManyStreams("too many streams", retry_after_s=7), 429, "7"),
        (DecodeBusy("decoding"), 503, str(DecodeBusy.retry_after_s)),
        (NotFound("gone"), 404, None),
    ],
)
def test_the_one_handler_keeps_each_errors_status_and_headers(error, status, retry_after):
    app = create_app(SETTINGS)

    async def fail():
        raise error

    app.add_api_route("/fail", fail)
    r = TestClient(app).get("/fail")  # no lifespan: the route needs no Redis
    assert (r.status_code, r.headers.get("retry-after"), r.json()) == (status, retry_after, {"detail": error.detail})


def test_every_error_class_lives_in_service_errors():
    from service.errors import AlvaError

    for module in sorted((ROOT / "service").rglob("*.py")):
        if module.name != "errors.py":
            assert not re.search(r"class \w+\(AlvaError\)", module.read_text()), module.relative_to(ROOT)
    assert len(AlvaError.__subclasses__()) >= 12
