"""Teachers: anything that turns an ``AnnotationRequest`` into ``<think>..</think><answer>..</answer>``.

The interface (``teacher_base``) is one method, ``annotate(request) -> TeacherReply``; a teacher
never raises for a bad reply or a failed request: it returns the text it got (possibly empty)
and says what went wrong in ``meta["error"]`` / ``meta["finish_reason"]`` / ``meta["refusal"]``,
so the engine can count it and the quality-control stages filter it.

* ``TemplateTeacher`` (``template_teacher.py``): offline, deterministic, the embedded default.
* ``OpenAICompatibleTeacher``: any OpenAI-compatible chat endpoint (Gemini's
  ``https://generativelanguage.googleapis.com/v1beta/openai/``, vLLM, Ollama, llama.cpp
  server) through the ``openai`` client: frames as base64 data URLs, a concurrency limit,
  timeouts, retries with exponential backoff on 429 / 5xx / timeouts, a sqlite cache keyed
  by the prompt version and the inputs, the API key read from an environment variable.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import random
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from .prompts import load_template
from .teacher_base import Teacher, TeacherError, TeacherReply
from .template_teacher import TemplateTeacher


# --------------------------------------------------------------------------------------
# Cache
# --------------------------------------------------------------------------------------


class TeacherCache:
    """A sqlite file mapping a request key to a complete reply. Safe across threads and processes."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, timeout=30)
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("CREATE TABLE IF NOT EXISTS replies (key TEXT PRIMARY KEY, text TEXT NOT NULL, meta TEXT NOT NULL)")
            self._db.commit()

    def get(self, key: str) -> TeacherReply | None:
        with self._lock:
            row = self._db.execute("SELECT text, meta FROM replies WHERE key = ?", (key,)).fetchone()
        return None if row is None else TeacherReply(row[0], json.loads(row[1]))

    def put(self, key: str, reply: TeacherReply) -> None:
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO replies VALUES (?, ?, ?)", (key, reply.text, json.dumps(reply.meta)))
            self._db.commit()

    def __len__(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM replies").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()


# --------------------------------------------------------------------------------------
# OpenAI-compatible teacher
# --------------------------------------------------------------------------------------

_MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}
_LOCAL_HOSTS = {"127.0.0.1", "localhost", "::1", "0.0.0.0"}


def _data_url(path: Path) -> str:
    mime = _MIME.get(path.suffix.lower())
    if mime is None:
        raise ValueError(f"{path}: only PNG/JPEG frames can be sent to a teacher")
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


class OpenAICompatibleTeacher:
    """Chat-completions teacher. Thread-safe: at most ``concurrency`` requests are in flight."""

    name = "openai"

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key_env: str = "MOBILEVLA_TEACHER_API_KEY",
        concurrency: int = 4,
        timeout: float = 60.0,
        max_retries: int = 4,
        *,
        backoff_s: float = 0.5,
        max_backoff_s: float = 20.0,
        temperature: float = 0.2,
        max_tokens: int = 512,
        max_images: int = 4,
        prompt_version: str = "v1",
        cache: TeacherCache | None = None,
        behaviors: tuple[str, ...] | None = None,
        limits_text: dict[str, str] | None = None,
    ):
        try:
            import openai
        except ImportError:
            raise TeacherError("the OpenAI-compatible teacher needs the openai client: pip install 'mobilevla[teacher]'") from None
        key = os.environ.get(api_key_env, "")
        if not key:
            host = urlparse(base_url).hostname or ""
            if host not in _LOCAL_HOSTS:
                raise TeacherError(f"set the API key for {base_url} in the environment variable {api_key_env}")
            key = "not-needed"  # local vLLM / Ollama / llama.cpp servers accept any key
        self._openai = openai
        self.client = openai.OpenAI(base_url=base_url, api_key=key, timeout=timeout, max_retries=0)
        self.base_url, self.model = base_url, model
        self.concurrency = int(concurrency)
        self.timeout, self.max_retries = float(timeout), int(max_retries)
        self.backoff_s, self.max_backoff_s = float(backoff_s), float(max_backoff_s)
        self.temperature, self.max_tokens, self.max_images = temperature, max_tokens, max_images
        self.prompt_version = prompt_version
        self.version = f"openai:{model}:prompt-{prompt_version}"
        self.cache = cache
        self.behaviors = behaviors
        self.limits_text = limits_text or {}
        self._slots = threading.BoundedSemaphore(self.concurrency)

    # -- request building -------------------------------------------------------------

    def messages(self, request) -> list[dict[str, Any]]:
        tpl = load_template(request.granularity, self.prompt_version)
        kw = {"limits": self.limits_text.get(request.embodiment, "")}
        if self.behaviors:
            kw["behaviors"] = self.behaviors
        system, user = tpl.render(request, **kw)
        content: list[dict[str, Any]] = [{"type": "text", "text": user}]
        for p in request.frame_files().get("rgb", [])[-self.max_images :]:
            content.append({"type": "image_url", "image_url": {"url": _data_url(p)}})
        return [{"role": "system", "content": system}, {"role": "user", "content": content}]

    def cache_key(self, request) -> str:
        tpl = load_template(request.granularity, self.prompt_version)
        h = hashlib.sha256()
        for part in (self.prompt_version, tpl.fingerprint, self.model, repr(self.temperature), str(self.max_tokens),
                     str(self.max_images), request.content_hash()):
            h.update(part.encode("utf-8"))
            h.update(b"\0")
        return h.hexdigest()

    # -- calling ----------------------------------------------------------------------

    def annotate(self, request) -> TeacherReply:
        key = self.cache_key(request)
        if self.cache is not None:
            hit = self.cache.get(key)
            if hit is not None:
                hit.meta = dict(hit.meta, cached=True)
                return hit
        try:
            messages = self.messages(request)
        except (OSError, ValueError) as e:
            return TeacherReply("", {"teacher": self.name, "model": self.model, "error": f"cannot build the request: {e}"})
        with self._slots:
            reply = self._call(messages)
        if self.cache is not None and reply.ok:
            self.cache.put(key, reply)
        return reply

    def _delay(self, attempt: int, retry_after: str | None) -> float:
        if retry_after:
            try:
                return min(float(retry_after), self.max_backoff_s)
            except ValueError:
                pass
        base = self.backoff_s * (2 ** attempt)
        return min(base * (0.5 + random.random() / 2), self.max_backoff_s)

    def _call(self, messages: list[dict[str, Any]]) -> TeacherReply:
        oa = self._openai
        meta: dict[str, Any] = {"teacher": self.name, "model": self.model, "attempts": 0, "errors": []}
        t0 = time.monotonic()
        for attempt in range(self.max_retries + 1):
            meta["attempts"] = attempt + 1
            retry_after = None
            try:
                resp = self.client.chat.completions.create(
                    model=self.model, messages=messages, temperature=self.temperature, max_tokens=self.max_tokens
                )
            except oa.APIStatusError as e:  # 4xx / 5xx with a body
                meta["errors"].append(f"HTTP {e.status_code}")
                if e.status_code == 429 or e.status_code >= 500 or e.status_code == 408:
                    retry_after = e.response.headers.get("retry-after") if e.response is not None else None
                else:
                    meta["error"] = f"HTTP {e.status_code}: {str(e)[:200]}"
                    break
            except oa.APITimeoutError:
                meta["errors"].append("timeout")
            except oa.APIConnectionError as e:
                meta["errors"].append(f"connection: {str(e)[:100]}")
            except (oa.APIResponseValidationError, ValueError) as e:  # a body that is not a completion
                meta["error"] = f"malformed response: {str(e)[:200]}"
                break
            else:
                meta["latency_s"] = round(time.monotonic() - t0, 3)
                return self._reply(resp, meta)
            if attempt < self.max_retries:
                time.sleep(self._delay(attempt, retry_after))
        else:
            meta["error"] = f"gave up after {meta['attempts']} attempt(s): {', '.join(meta['errors'])}"
        meta["latency_s"] = round(time.monotonic() - t0, 3)
        return TeacherReply("", meta)

    def _reply(self, resp: Any, meta: dict[str, Any]) -> TeacherReply:
        choices = getattr(resp, "choices", None)
        if not choices:
            meta["error"] = "malformed response: no choices"
            return TeacherReply("", meta)
        ch = choices[0]
        msg = getattr(ch, "message", None)
        meta["finish_reason"] = getattr(ch, "finish_reason", None) or "stop"
        usage = getattr(resp, "usage", None)
        if usage is not None:
            meta["usage"] = {"prompt_tokens": getattr(usage, "prompt_tokens", None), "completion_tokens": getattr(usage, "completion_tokens", None)}
        refusal = getattr(msg, "refusal", None) if msg is not None else None
        text = getattr(msg, "content", None) if msg is not None else None
        if refusal or meta["finish_reason"] == "content_filter":
            meta["refusal"] = refusal or "content_filter"
        if not isinstance(text, str):
            text = ""
            if not meta.get("refusal"):
                meta["error"] = "malformed response: message has no text content"
        return TeacherReply(text, meta)


def build_teacher(tcfg, *, prompt_version: str = "v1", cache_path: str | os.PathLike | None = None, qc=None,
                  behaviors: tuple[str, ...] | None = None) -> Teacher:
    """A teacher from a ``TeacherConfig``; ``cache_path`` is used when ``tcfg.cache`` is empty."""
    if tcfg.kind == "template":
        return TemplateTeacher(goal_check=tcfg.goal_check, goal_claim_range_m=tcfg.goal_claim_range_m, instruction_part=tcfg.instruction_part)
    cache = None
    if tcfg.cache != "off":
        path = tcfg.cache or cache_path
        if path:
            cache = TeacherCache(path)
    limits = {}
    if qc is not None:
        for emb in ("go2", "g1"):
            lim = qc.limits(emb)
            limits[emb] = f"vx {lim.vx[0]:g}..{lim.vx[1]:g} m/s, vy {lim.vy[0]:g}..{lim.vy[1]:g} m/s, omega {lim.omega[0]:g}..{lim.omega[1]:g} rad/s"
    return OpenAICompatibleTeacher(
        tcfg.base_url, tcfg.model, tcfg.api_key_env, tcfg.concurrency, tcfg.timeout_s, tcfg.max_retries,
        backoff_s=tcfg.backoff_s, max_backoff_s=tcfg.max_backoff_s, temperature=tcfg.temperature,
        max_tokens=tcfg.max_tokens, max_images=tcfg.max_images, prompt_version=prompt_version, cache=cache,
        behaviors=behaviors, limits_text=limits,
    )


__all__ = ["TeacherReply", "Teacher", "TeacherError", "TeacherCache", "TemplateTeacher", "OpenAICompatibleTeacher", "build_teacher"]
