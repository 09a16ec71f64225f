"""A fake VLM: a real HTTP server speaking the OpenAI Chat Completions protocol, for tests.

It records every request, and can be scripted: the replies of each stage (a string or a
function of the request body), a latency per stage, and faults served before normal replies
(an HTTP status with optional Retry-After, a hang past the client's timeout, a malformed body,
a connection reset, an answer dripped a byte at a time), or at random for a set share of calls
(`fail_share`, seeded). A request with an `image_url` part is a Stage-1 call, unless its text
asks for one of "0, 1, 2 or 3": that is a one-stage call (`mode: "one-stage"`, stage 3, answered
by `one_stage_reply`); one without images is Stage 2.

It speaks the parts of the protocol the Stage-2 options use: `n` (n choices; `sample_reply`
scripts each choice, as a list or a function of (body, index); `accept_n=False` refuses `n` with
a 400 naming it; `max_choices` returns fewer), `logprobs`/`top_logprobs` (the first token's
alternatives from `digit_probs`, a dict or a function of the body; `return_logprobs=False` leaves
them out; `refuse_logprobs=True` answers 400 naming them), and the explain prompt
(prompts/stage2_explain.txt, answered by `explain_reply`). Prefix (`progress`) and leave-one-out
(`influence`) calls are Ψ_C prompts with fewer summaries: `stage2_reply` as a function of the
body tells them apart (`summaries_in(body)`).

Run alone (for benchmarks and manual tries): `python -m alva.testing.fakevlm --port 8100`.
"""

from __future__ import annotations

import argparse
import json
import math
import random
import re
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Callable

Reply = str | Callable[[dict], str]
ONE_STAGE = 3  # the stage number of a one-stage call (images, and a digit asked for)
SCORE_QUESTION = re.compile(r"\b0, 1, 2,? or 3\b")  # every template that asks for a score says this


def call_stage(body: dict) -> int:
    """1 (Stage 1: images), 2 (Stage 2: text only) or ONE_STAGE (images, and a score asked for)."""
    if not image_urls(body):
        return 2
    return ONE_STAGE if SCORE_QUESTION.search(prompt_text(body)) else 1


ChoiceReply = list[str] | Callable[[dict, int], str]
DigitProbs = dict[str, float] | Callable[[dict], dict[str, float]]
EXPLAIN_MARK = "did the agent first go wrong"  # a phrase of prompts/stage2_explain.txt


def prompt_text(body: dict) -> str:
    parts = body["messages"][-1]["content"]
    if isinstance(parts, str):
        return parts
    return "".join(p.get("text", "") for p in parts if p.get("type") == "text")


def image_urls(body: dict) -> list[str]:
    parts = body["messages"][-1]["content"]
    if isinstance(parts, str):
        return []
    return [p["image_url"]["url"] for p in parts if p.get("type") == "image_url"]


def summaries_in(body: dict) -> list[str]:
    """The `SUMMARY[a-b]` labels (default_summary's) in a Stage-2 prompt, in order."""
    return re.findall(r"SUMMARY\[[^\]]*\]", prompt_text(body))


def is_explain(body: dict) -> bool:
    return EXPLAIN_MARK in prompt_text(body)


def default_summary(body: dict) -> str:
    """Names the segment's frame range, so tests can check the order of summaries in Stage 2."""
    found = re.search(r"timesteps (\d+) to (\d+)", prompt_text(body))
    return f"SUMMARY[{found.group(1)}-{found.group(2)}]" if found else "SUMMARY[?]"


@dataclass
class Fault:
    status: int = 500
    retry_after: str | None = None
    hang_s: float = 0.0  # sleep before answering (past the client's timeout: a hang)
    body: bytes | None = None  # a raw body instead of an error JSON (e.g. malformed JSON with 200)
    stage: int | None = None  # only for calls of this stage (1, 2 or ONE_STAGE); None: any call
    reset: bool = False  # drop the connection with a TCP reset instead of answering
    drip_s: float = 0.0  # send the (normal) answer one byte every drip_s s: no single read times out


@dataclass
class Call:
    body: dict
    stage: int
    started: float
    ended: float = 0.0
    headers: dict = field(default_factory=dict)
    fault: Fault | None = None  # the fault served instead of a normal answer, if any

    @property
    def prompt(self) -> str:
        return prompt_text(self.body)

    @property
    def images(self) -> list[str]:
        return image_urls(self.body)


@dataclass
class FakeVLM:
    host: str = "127.0.0.1"
    port: int = 0
    stage1_reply: Reply = default_summary
    stage2_reply: Reply = "3"
    one_stage_reply: Reply = "3"
    stage1_latency_s: float = 0.0
    stage2_latency_s: float = 0.0
    one_stage_latency_s: float = 0.0
    explain_reply: Reply = "none"
    sample_reply: ChoiceReply | None = None  # choice i of a Ψ_C call; None: stage2_reply for every choice
    accept_n: bool = True
    max_choices: int | None = None
    digit_probs: DigitProbs | None = None  # None: 0.7 on the answer's first token, the rest spread
    return_logprobs: bool = True
    refuse_logprobs: bool = False
    calls: list[Call] = field(default_factory=list)
    faults: deque = field(default_factory=deque)
    fail_share: float = 0.0  # after the scripted faults: this share of calls gets `share_fault`
    share_fault: Fault | list[Fault] = field(default_factory=lambda: Fault(status=503))  # a list: one at random
    seed: int = 0
    _rng: random.Random = field(default_factory=random.Random)
    _lock: threading.Lock = field(default_factory=threading.Lock)

    # --- scripting ----------------------------------------------------------------------
    def fail_next(self, n: int = 1, **fault: Any) -> None:
        with self._lock:
            self.faults.extend(Fault(**fault) for _ in range(n))

    def reset(self) -> None:
        with self._lock:
            self.calls.clear()
            self.faults.clear()
            self.fail_share, self.share_fault = 0.0, Fault(status=503)
            self._rng = random.Random(self.seed)
        self.stage1_reply, self.stage2_reply, self.one_stage_reply = default_summary, "3", "3"
        self.stage1_latency_s = self.stage2_latency_s = self.one_stage_latency_s = 0.0
        self.explain_reply, self.sample_reply = "none", None
        self.accept_n, self.max_choices = True, None
        self.digit_probs, self.return_logprobs, self.refuse_logprobs = None, True, False

    def stage_calls(self, stage: int) -> list[Call]:
        with self._lock:
            return [c for c in self.calls if c.stage == stage and c.ended]

    @property
    def requests(self) -> list[dict]:
        with self._lock:
            return [c.body for c in self.calls]

    @property
    def base_url(self) -> str:
        return f"http://{self.host}:{self.port}/v1"

    # --- serving ------------------------------------------------------------------------
    def _take_fault(self, stage: int) -> Fault | None:
        with self._lock:
            for fault in list(self.faults):
                if fault.stage in (None, stage):
                    self.faults.remove(fault)
                    return fault
            if self.fail_share and self._rng.random() < self.fail_share:
                kinds = self.share_fault if isinstance(self.share_fault, list) else [self.share_fault]
                return self._rng.choice(kinds)
        return None

    def injected(self, stage: int | None = None) -> int:
        """How many calls (of a stage) were served a fault."""
        with self._lock:
            return sum(1 for c in self.calls if c.fault is not None and stage in (None, c.stage))

    def handle(self, body: dict, headers: dict | None = None) -> tuple[int, dict[str, str], bytes, Fault | None]:
        stage = call_stage(body)
        call = Call(body=body, stage=stage, started=time.monotonic(), headers=dict(headers or {}))
        with self._lock:
            self.calls.append(call)
        fault = call.fault = self._take_fault(stage)
        if fault is not None and not fault.drip_s:
            time.sleep(fault.hang_s)
            call.ended = time.monotonic()
            headers = {"Retry-After": fault.retry_after} if fault.retry_after is not None else {}
            payload = (
                fault.body
                if fault.body is not None
                else json.dumps({"error": {"message": f"fake fault {fault.status}"}}).encode()
            )
            return fault.status, headers, payload, fault
        time.sleep({1: self.stage1_latency_s, 2: self.stage2_latency_s, ONE_STAGE: self.one_stage_latency_s}[stage])
        refused = self._refused(body)
        if refused is not None:
            call.ended = time.monotonic()
            return 400, {}, json.dumps({"error": {"message": refused, "type": "invalid_request_error"}}).encode(), None
        n = int(body.get("n", 1))
        if self.max_choices is not None:
            n = min(n, self.max_choices)
        choices = []
        for i in range(n):
            text = self._text(body, stage, i)
            choice: dict[str, Any] = {"index": i, "message": {"role": "assistant", "content": text}}
            if body.get("logprobs") and self.return_logprobs:
                choice["logprobs"] = {"content": [self._first_token(body, text)]}
            choices.append(choice | {"finish_reason": "stop"})
        call.ended = time.monotonic()
        answer = {
            "id": f"fake-{len(self.calls)}",
            "object": "chat.completion",
            "model": body.get("model", "fake"),
            "choices": choices,
            "usage": {"prompt_tokens": 0, "completion_tokens": 0, "total_tokens": 0},
        }
        return 200, {}, json.dumps(answer).encode(), fault

    def _refused(self, body: dict) -> str | None:
        """The 400 message of a parameter this fake is told not to take, if the body sends one."""
        if not self.accept_n and body.get("n", 1) != 1:
            return "Unsupported parameter: 'n' is not supported with this model."
        if self.refuse_logprobs and ("logprobs" in body or "top_logprobs" in body):
            return "Unsupported parameter: 'logprobs' is not supported with this model."
        return None

    def _text(self, body: dict, stage: int, index: int) -> str:
        if stage == 1:
            reply: Reply = self.stage1_reply
        elif stage == ONE_STAGE:
            reply = self.one_stage_reply
        elif is_explain(body):
            reply = self.explain_reply
        elif self.sample_reply is not None:
            if callable(self.sample_reply):
                return self.sample_reply(body, index)
            return self.sample_reply[min(index, len(self.sample_reply) - 1)]
        else:
            reply = self.stage2_reply
        return reply(body) if callable(reply) else reply

    def _first_token(self, body: dict, text: str) -> dict:
        """The protocol's `logprobs.content[0]`: the first token and its top alternatives."""
        token = text.strip()[:1] or text[:1]
        if self.digit_probs is not None:
            probs = self.digit_probs(body) if callable(self.digit_probs) else self.digit_probs
        elif token in "0123" and token:
            probs = {d: 0.7 if d == token else 0.1 for d in "0123"}
        else:
            probs = {token: 0.7, **{d: 0.075 for d in "0123"}}
        top = int(body.get("top_logprobs") or 0)
        ranked = sorted(probs.items(), key=lambda kv: -kv[1])[:top]
        alternatives = [{"token": t, "logprob": math.log(p) if p > 0 else -9999.0} for t, p in ranked]
        logprob = math.log(probs[token]) if probs.get(token, 0) > 0 else -9999.0
        return {"token": token, "logprob": logprob, "top_logprobs": alternatives}

    def start(self) -> "FakeVLM":
        fake = self
        self._rng = random.Random(self.seed)

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def do_POST(self):
                length = int(self.headers.get("content-length", 0))
                raw = self.rfile.read(length)
                if not self.path.rstrip("/").endswith("/chat/completions"):
                    return self._send(404, {}, b'{"error": "not found"}')
                try:
                    body = json.loads(raw)
                except ValueError:
                    return self._send(400, {}, b'{"error": "bad json"}')
                status, headers, payload, fault = fake.handle(body, self.headers)
                if fault is not None and fault.reset:
                    return self._reset()
                self._send(status, headers, payload, fault.drip_s if fault else 0.0)

            def _reset(self):
                # SO_LINGER 0: close() sends RST, the client sees "connection reset by peer".
                self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                self.connection.close()
                self.close_connection = True

            def _send(self, status, headers, payload, drip_s=0.0):
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(payload)))
                    for k, v in headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    if not drip_s:
                        return self.wfile.write(payload)
                    self.wfile.flush()
                    for i in range(len(payload)):  # bounded: one byte per step
                        self.wfile.write(payload[i : i + 1])
                        self.wfile.flush()
                        time.sleep(drip_s)
                except (BrokenPipeError, ConnectionResetError, OSError):
                    pass  # the client gave up (a timeout): nothing to answer

        self._server = ThreadingHTTPServer((self.host, self.port), Handler)
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, default=8100)
    parser.add_argument("--stage1-latency", type=float, default=0.0)
    parser.add_argument("--stage2-latency", type=float, default=0.0)
    parser.add_argument("--stage2-reply", default="3")
    parser.add_argument("--one-stage-reply", default="3")
    args = parser.parse_args()
    server = FakeVLM(
        port=args.port,
        stage1_latency_s=args.stage1_latency,
        stage2_latency_s=args.stage2_latency,
        stage2_reply=args.stage2_reply,
        one_stage_reply=args.one_stage_reply,
    ).start()
    print(f"fake VLM at {server.base_url}", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        server.stop()
