"""The `openai` provider against the fake VLM over real HTTP: protocol, retries, limits."""

import base64
import time

import pytest

from worker.vlm.base import VLMError
from worker.vlm.openai import OpenAIVLM, parse_retry_after

JPEG = b"\xff\xd8\xff\xe0fakejpeg"
PNG = b"\x89PNG\r\n\x1a\nfakepng"


def make(fake, **kw):
    args = dict(
        base_url=fake.base_url,
        model="fake-vlm",
        api_key="sk-test",
        timeout_s=1.0,
        max_attempts=3,
        backoff_s=0.01,
        backoff_max_s=2.0,
    )
    args.update(kw)
    return OpenAIVLM(**args)


def test_sends_chat_completions_with_data_url_images(fake_vlm):
    fake_vlm.stage1_reply = "the agent turned left"
    answer = make(fake_vlm).complete("describe", [JPEG, PNG], max_tokens=77)
    assert answer == "the agent turned left"
    (call,) = fake_vlm.calls
    assert call.body["model"] == "fake-vlm" and call.body["max_tokens"] == 77
    assert "temperature" not in call.body  # none set: the provider's default decoding
    assert call.images == [
        "data:image/jpeg;base64," + base64.b64encode(JPEG).decode(),
        "data:image/png;base64," + base64.b64encode(PNG).decode(),
    ]
    assert call.prompt == "describe"


def test_text_only_call_has_no_image(fake_vlm):
    assert make(fake_vlm).complete("score it", [], max_tokens=4) == "3"
    assert fake_vlm.calls[0].stage == 2 and fake_vlm.calls[0].images == []


@pytest.mark.parametrize("status", [500, 502, 503, 429])
def test_transient_errors_are_retried(fake_vlm, status):
    fake_vlm.fail_next(2, status=status)
    assert make(fake_vlm).complete("p", [JPEG], 8).startswith("SUMMARY")
    assert len(fake_vlm.calls) == 3


def test_retry_after_is_honoured(fake_vlm):
    fake_vlm.fail_next(1, status=429, retry_after="0.6")
    began = time.monotonic()
    make(fake_vlm, backoff_s=0.001).complete("p", [], 4)
    assert time.monotonic() - began >= 0.55
    assert len(fake_vlm.calls) == 2


def test_timeouts_are_retried_then_fail(fake_vlm):
    fake_vlm.fail_next(3, hang_s=1.5, status=200)
    began = time.monotonic()
    with pytest.raises(VLMError, match="timed out"):
        make(fake_vlm, timeout_s=0.3).complete("p", [], 4)
    assert len(fake_vlm.calls) == 3
    assert time.monotonic() - began < 5


def test_attempts_are_bounded(fake_vlm):
    fake_vlm.fail_next(10, status=503)
    with pytest.raises(VLMError, match="HTTP 503"):
        make(fake_vlm, max_attempts=4).complete("p", [], 4)
    assert len(fake_vlm.calls) == 4


def test_client_errors_are_not_retried(fake_vlm):
    fake_vlm.fail_next(1, status=400)
    with pytest.raises(VLMError, match="HTTP 400"):
        make(fake_vlm).complete("p", [], 4)
    assert len(fake_vlm.calls) == 1


@pytest.mark.parametrize(
    "body",
    [
        b"not json",
        b'{"choices": []}',
        b'{"choices": [{"message": {}}]}',
        b'{"choices": [{"message": {"content": null}}]}',
    ],
)
def test_malformed_answers_fail_clearly(fake_vlm, body):
    fake_vlm.fail_next(1, status=200, body=body)
    with pytest.raises(VLMError, match="malformed response"):
        make(fake_vlm).complete("p", [], 4)


def test_unreachable_server_fails_after_bounded_attempts():
    vlm = OpenAIVLM(base_url="http://127.0.0.1:9/v1", model="m", timeout_s=0.5, max_attempts=2, backoff_s=0.01)
    with pytest.raises(VLMError, match="unreachable"):
        vlm.complete("p", [], 4)


def test_parse_retry_after():
    assert parse_retry_after("3") == 3.0
    assert parse_retry_after(None) is None and parse_retry_after("soon") is None
    assert 0 <= parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT") <= 0.0 + 1e-9
