"""The OpenAI-compatible teacher against a real local HTTP server, through the real openai client.

The server implements POST /v1/chat/completions; the requested model name picks its behaviour:
good, echo (answers from the prompt's facts), malformed (a body that is not JSON), truncated
(finish_reason "length"), slow (beyond the client timeout), 429 or 500 once then success, refuse.
"""

from __future__ import annotations

import base64
import json
import re
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from mobilevla.data.config import DataConfig, QCConfig
from mobilevla.data.engine import generate, load_sources
from mobilevla.data.quality import check
from mobilevla.data.requests import SourceTrajectory, plan_requests
from mobilevla.data.synthetic import write_corridor_trajectory
from mobilevla.data.teachers import OpenAICompatibleTeacher, TeacherCache, TeacherError
from mobilevla.types import BehaviorVocab

GOOD = '<think>The table is ahead past the red chair. So I move forward.</think><answer>{"velocity":[0.5,0.0,0.0],"behavior":"locomotion"}</answer>'


class _Server:
    def __init__(self, delay_s: float = 0.0):
        self.calls: dict[str, int] = {}
        self.bodies: list[dict] = []
        self.headers: list[dict] = []
        self.in_flight = 0
        self.max_in_flight = 0
        self.delay_s = delay_s
        self.lock = threading.Lock()
        outer = self

        class H(BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def _send(self, code, body, headers=None):
                data = body if isinstance(body, bytes) else json.dumps(body).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                for k, v in (headers or {}).items():
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(data)

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                model = body["model"]
                with outer.lock:
                    n = outer.calls[model] = outer.calls.get(model, 0) + 1
                    outer.bodies.append(body)
                    outer.headers.append({k.lower(): v for k, v in self.headers.items()})
                    outer.in_flight += 1
                    outer.max_in_flight = max(outer.max_in_flight, outer.in_flight)
                try:
                    outer.handle(self, model, body, n)
                finally:
                    with outer.lock:
                        outer.in_flight -= 1

        class _Quiet(ThreadingHTTPServer):
            def handle_error(self, request, client_address):  # a client that timed out and left: expected here
                import sys

                if not issubclass(sys.exc_info()[0] or Exception, (BrokenPipeError, ConnectionResetError)):
                    super().handle_error(request, client_address)

        self.httpd = _Quiet(("127.0.0.1", 0), H)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    @staticmethod
    def completion(text, finish="stop", refusal=None):
        return {"id": "c1", "object": "chat.completion", "created": 0, "model": "m",
                "choices": [{"index": 0, "finish_reason": finish,
                             "message": {"role": "assistant", "content": text, "refusal": refusal}}],
                "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15}}

    def handle(self, h, model, body, n):
        if self.delay_s:
            time.sleep(self.delay_s)
        if model == "good":
            h._send(200, self.completion(GOOD))
        elif model == "echo":
            h._send(200, self.completion(echo_reply(body)))
        elif model == "malformed":
            h._send(200, b"{this is not json")
        elif model == "truncated":
            h._send(200, self.completion(GOOD[:60], finish="length"))
        elif model == "slow":
            time.sleep(1.0)
            h._send(200, self.completion(GOOD))
        elif model == "429":
            h._send(429, {"error": {"message": "rate limited"}}, {"Retry-After": "0"}) if n == 1 else h._send(200, self.completion(GOOD))
        elif model == "500":
            h._send(500, {"error": {"message": "boom"}}) if n == 1 else h._send(200, self.completion(GOOD))
        elif model == "refuse":
            h._send(200, self.completion(None, refusal="I cannot help with that."))
        elif model == "bad-request":
            h._send(400, {"error": {"message": "bad model"}})
        else:
            h._send(404, {"error": {"message": "unknown model"}})

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *a):
        self.httpd.shutdown()
        self.httpd.server_close()


def echo_reply(body) -> str:
    """A teacher that reads the facts in our prompt and answers correctly (malformed every 5th step)."""
    user = body["messages"][1]["content"][0]["text"]
    instr = re.search(r"Instruction: (.*)", user).group(1)
    think = f"The instruction says: {instr} So I follow it."
    m = re.search(r"The executed plan was: (.*)", user)
    if m:
        return f"<think>{think}</think><answer>{m.group(1)}</answer>"
    m = re.search(r'"nav_command": "([^"]+)"', user)
    if m:
        return f"<think>{think}</think><answer>{m.group(1)}</answer>"
    act = re.search(r'"action": \{\s*"behavior": "(\w+)",\s*"omega": ([-\d.e]+),\s*"vx": ([-\d.e]+),\s*"vy": ([-\d.e]+)', user)
    b, w, vx, vy = act.groups()
    if float(vx) == 0.0 and float(w) > 0:
        return "<think>broken reply without closing tags"
    return f"<think>{think}</think><answer>{json.dumps({'velocity': [float(vx), float(vy), float(w)], 'behavior': b})}</answer>"


@pytest.fixture(scope="module")
def plan(tmp_path_factory):
    d = tmp_path_factory.mktemp("traj") / "ep0"
    write_corridor_trajectory(d, "ep0")
    return plan_requests([SourceTrajectory.load(d)], DataConfig(mix={"step": 1.0}))


@pytest.fixture()
def server():
    with _Server() as s:
        yield s


def teacher(url, model, **kw):
    kw.setdefault("timeout", 5.0)
    kw.setdefault("max_retries", 2)
    kw.setdefault("backoff_s", 0.01)
    return OpenAICompatibleTeacher(url, model, api_key_env="MOBILEVLA_TEST_KEY", **kw)


def test_good_reply_sends_images_and_key(server, plan, monkeypatch):
    monkeypatch.setenv("MOBILEVLA_TEST_KEY", "sk-test-123")
    req = plan[3]
    rep = teacher(server.url, "good").annotate(req)
    assert rep.ok and rep.text == GOOD and rep.meta["attempts"] == 1
    assert server.headers[-1]["authorization"] == "Bearer sk-test-123"
    content = server.bodies[-1]["messages"][1]["content"]
    images = [c["image_url"]["url"] for c in content if c["type"] == "image_url"]
    frames = req.frame_files()["rgb"]
    assert len(images) == len(frames) and images[-1].startswith("data:image/png;base64,")
    assert base64.b64decode(images[-1].split(",", 1)[1]) == frames[-1].read_bytes()
    assert req.instruction in content[0]["text"]


def test_retries_on_429_and_500(server, plan):
    for model in ("429", "500"):
        rep = teacher(server.url, model).annotate(plan[0])
        assert rep.ok and rep.text == GOOD and rep.meta["attempts"] == 2, rep.meta
        assert server.calls[model] == 2


def test_no_retry_on_400(server, plan):
    rep = teacher(server.url, "bad-request").annotate(plan[0])
    assert not rep.ok and "HTTP 400" in rep.meta["error"] and server.calls["bad-request"] == 1


def test_late_reply_times_out_and_gives_up(server, plan):
    t0 = time.monotonic()
    rep = teacher(server.url, "slow", timeout=0.3, max_retries=1).annotate(plan[0])
    assert not rep.ok and "timeout" in rep.meta["error"] and rep.meta["attempts"] == 2
    assert time.monotonic() - t0 < 1.5


def test_malformed_truncated_and_refused_replies_are_counted_not_raised(server, plan):
    vocab, qc = BehaviorVocab(), QCConfig()
    results = {}
    for model in ("malformed", "truncated", "refuse"):
        rep = teacher(server.url, model).annotate(plan[0])
        assert not rep.ok
        results[model] = check(plan[0], rep.text, rep.meta, vocab=vocab, qc=qc)
    assert (results["malformed"].failed_stage, results["malformed"].reason) == ("raw", "teacher error")
    assert (results["truncated"].failed_stage, results["truncated"].reason) == ("format", "truncated reply")
    assert (results["refuse"].failed_stage, results["refuse"].reason) == ("raw", "teacher refused")


def test_cache_keyed_by_prompt_version_and_inputs(server, plan, tmp_path):
    cache = TeacherCache(tmp_path / "c.sqlite")
    t = teacher(server.url, "good", cache=cache)
    assert not t.annotate(plan[0]).meta.get("cached")
    again = t.annotate(plan[0])
    assert again.meta.get("cached") and again.text == GOOD and server.calls["good"] == 1
    t.annotate(plan[1])  # other inputs: a new call
    assert server.calls["good"] == 2 and len(cache) == 2
    # truncated replies are not cached
    tt = teacher(server.url, "truncated", cache=cache)
    tt.annotate(plan[0])
    tt.annotate(plan[0])
    assert server.calls["truncated"] == 2


def test_remote_endpoint_needs_the_key(monkeypatch):
    monkeypatch.delenv("MOBILEVLA_TEST_KEY", raising=False)
    with pytest.raises(TeacherError, match="MOBILEVLA_TEST_KEY"):
        OpenAICompatibleTeacher("https://generativelanguage.googleapis.com/v1beta/openai/", "gemini-2.5-flash", api_key_env="MOBILEVLA_TEST_KEY")


def test_concurrency_limit_and_speedup(plan):
    with _Server(delay_s=0.2) as s:
        t = teacher(s.url, "good", concurrency=4)
        t0 = time.monotonic()
        threads = [threading.Thread(target=t.annotate, args=(plan[i % len(plan)],)) for i in range(8)]
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        took = time.monotonic() - t0
    assert s.max_in_flight == 4  # never more than the limit, and the limit is used
    assert took < 8 * 0.2 * 0.6


def test_engine_with_api_teacher_end_to_end(tmp_path):
    write_corridor_trajectory(tmp_path / "t" / "ep0", "ep0")
    with _Server(delay_s=0.01) as s:
        cfg = DataConfig()
        cfg.teacher.kind, cfg.teacher.base_url, cfg.teacher.model, cfg.teacher.concurrency = "openai", s.url, "echo", 3
        res = generate(load_sources([tmp_path / "t"]), tmp_path / "out", cfg, progress=False)
    stats = res.stats
    rows = {r["stage"]: r for r in stats["rows"]}
    assert rows["raw"]["input"] == res.planned == stats["generated"]
    # the echo teacher breaks its replies for in-place left turns: counted and filtered, the run goes on
    assert rows["format"]["reasons"].get("malformed tags", 0) >= 1
    assert stats["final"]["total"] >= res.planned - rows["format"]["input"] + rows["format"]["retained"] - 1
    assert stats["final"]["total"] > 0
    from mobilevla.schema import validate_file

    assert list(validate_file(res.dataset, check_files=True)) == []
    rec = json.loads(res.dataset.read_text().splitlines()[0])
    assert rec["provenance"]["teacher"] == "openai" and rec["provenance"]["prompt_version"] == "v1"
