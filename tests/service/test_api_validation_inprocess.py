"""The cases of test_api_validation.py, run in-process: the app from `create_app(Settings(...))`
under FastAPI's TestClient (lifespan included), against the session's real Redis. No uvicorn,
no subprocess: the whole file runs in seconds. test_api_validation.py runs the same cases
through uvicorn over a loopback socket (marked slow).
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass

import pytest
from fastapi.testclient import TestClient
from redis import Redis

# The same cases, collected again here with this module's `api` and `client` fixtures.
from test_api_validation import *  # noqa: F401,F403
from test_api_validation import LIMITS

from alva.settings import Settings
from service.app import create_app


@dataclass
class InProcessAPI:
    app: object
    prefix: str

    def client(self) -> TestClient:
        # raise_server_exceptions=False: an unhandled error is a 500 answer, as under uvicorn.
        return TestClient(self.app, raise_server_exceptions=False)

    def redis_keys(self, redis_url: str) -> list[bytes]:
        return list(Redis.from_url(redis_url).scan_iter(match=f"{self.prefix}:a:*", count=1000))


@pytest.fixture(scope="module")
def api(redis_url):
    prefix = f"t{uuid.uuid4().hex[:10]}"
    limits = {k.removeprefix("ALVA_").lower(): v for k, v in LIMITS.items()}
    settings = Settings(redis_url=redis_url, key_prefix=prefix, **limits)
    yield InProcessAPI(create_app(settings), prefix)


@pytest.fixture
def client(api):
    with api.client() as c:  # `with`: runs the app's lifespan (Redis pools, waiters)
        yield c
