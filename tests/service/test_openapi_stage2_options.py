"""The OpenAPI document shows the Stage-2 options (from the pydantic `Options`) and their result
fields (`AssessmentOut`). In-process, no Redis."""

from __future__ import annotations

import pytest

from alva.records import OPTION_FIELDS
from alva.settings import Settings
from service.app import create_app
from service.errors import InvalidTrajectory
from service.trajectory import parse_options

SETTINGS = Settings(redis_url="redis://127.0.0.1:1")  # never reached: only the schema is read


@pytest.fixture(scope="module")
def schemas() -> dict:
    return create_app(SETTINGS).openapi()["components"]["schemas"]


def test_options_schema_documents_the_stage2_options(schemas):
    props = schemas["Options"]["properties"]
    assert props["samples"]["minimum"] == 1 and props["samples"]["maximum"] == 16 and props["samples"]["default"] == 1
    for name in ("distribution", "progress", "explain", "influence"):
        assert props[name]["type"] == "boolean" and props[name]["default"] is False
        assert props[name]["description"]


def test_assessment_out_has_every_option_field(schemas):
    props = schemas["AssessmentOut"]["properties"]
    assert set(OPTION_FIELDS) <= set(props)
    assert set(schemas["LocalisationOut"]["properties"]) == {"segment", "response", "valid"}
    assert "responses" in schemas["Stage2Out"]["properties"]


@pytest.mark.parametrize("bad", [{"samples": 0}, {"samples": 17}, {"samples": "many"}, {"explain": "maybe"}])
def test_bad_option_values_name_the_field(bad):
    with pytest.raises(InvalidTrajectory) as err:
        parse_options(bad, SETTINGS)
    assert f"options.{next(iter(bad))}" in str(err.value)
