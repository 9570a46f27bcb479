"""The resumable, concurrent CoT data engine: trajectories -> teacher -> QC -> MobileVLA-CoT.

Output folder layout::

    OUT/mobilevla_cot.jsonl     the dataset (retained records, in plan order)
    OUT/obs/<traj>/rgb/0000.png the observation files the records point to (hard links or copies)
    OUT/rejected.jsonl          every removed sample: stage, reason, detail, the reply
    OUT/stats.json, stats.md    the filtering table (paper's layout)
    OUT/review/queue.jsonl      the manual-verification queue; review/index.html shows it
    OUT/review/verdicts.jsonl   imported reviewer verdicts (applied on every finalize)
    OUT/work/run.json           what the journal was generated with (checked on resume)
    OUT/work/generations.jsonl  the journal: one teacher reply per line, flushed and fsynced

Crash safety: a reply is appended to the journal (flush + fsync) before anything depends on
it, a torn last line is cut off on the next run, and entries are deduplicated by id, so a kill
at any moment followed by a rerun loses no finished reply and duplicates none. Everything
after the journal (QC, files, statistics) is a pure function of the journal and the verdicts,
written atomically, so it is simply redone.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Iterable

from ..io import atomic_write_text, iter_jsonl_lines, parse_json_line, read_jsonl_values
from ..schema import OBJECTS, write_records
from ..types import BehaviorVocab
from .config import DataConfig
from .quality import QCResult, check, statistics, statistics_markdown, to_record
from .requests import AnnotationRequest, SourceTrajectory, plan_requests
from .review import VERDICTS, merge_verdicts, read_verdicts, write_review_queue
from .teachers import Teacher, TeacherReply, build_teacher

DATASET_FILE = "mobilevla_cot.jsonl"
JOURNAL = "work/generations.jsonl"
RUN_FILE = "work/run.json"


class ResumeMismatch(ValueError):
    """The output folder's journal was made with another teacher, prompt or plan."""


# --------------------------------------------------------------------------------------
# Journal
# --------------------------------------------------------------------------------------


class Journal:
    """Append-only JSONL of teacher replies, one line per reply, fsynced per line."""

    def __init__(self, path: Path, fsync: bool = True):
        self.path = path
        self.fsync = fsync
        path.parent.mkdir(parents=True, exist_ok=True)
        self._repair()
        self._fh = open(path, "a", encoding="utf-8")
        self._lock = threading.Lock()

    def _repair(self) -> None:
        """Cut a torn last line (a kill in the middle of a write)."""
        if not self.path.exists():
            return
        with open(self.path, "rb+") as fh:
            data = fh.read()
            if data and not data.endswith(b"\n"):
                fh.truncate(data.rfind(b"\n") + 1)

    def append(self, entry: dict[str, Any]) -> None:
        line = json.dumps(entry, ensure_ascii=False, allow_nan=False, separators=(",", ":")) + "\n"
        with self._lock:
            self._fh.write(line)
            self._fh.flush()
            if self.fsync:
                os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()

    @staticmethod
    def read(path: Path) -> dict[str, dict[str, Any]]:
        """id -> entry. A successful reply wins over a failed one; otherwise the first wins."""
        out: dict[str, dict[str, Any]] = {}
        if not path.exists():
            return out
        for n, line in iter_jsonl_lines(path):
            if not line.endswith("\n"):
                break  # torn tail
            try:
                e = parse_json_line(f"{path}:{n}", line)
            except ValueError:
                continue
            old = out.get(e.get("id"))
            if old is None or (old["meta"].get("error") and not e["meta"].get("error")):
                out[e["id"]] = e
        return out


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------


def _link_or_copy(src: Path, dst: Path) -> None:
    if dst.exists() and dst.stat().st_size == src.stat().st_size:
        return
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}")
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def materialize_observation(req: AnnotationRequest, out_dir: Path) -> dict[str, Any]:
    """Link the request's frames into ``OUT/obs/<traj>/`` and return the record's observation."""
    obs: dict[str, Any] = {}
    for mod, rels in req.frames.items():
        paths = []
        for rel in rels:
            dst_rel = f"obs/{req.traj_key}/{rel}"
            _link_or_copy(Path(req.folder) / rel, out_dir / dst_rel)
            paths.append(dst_rel)
        obs[mod] = {"paths": paths}
    if req.objects is not None:
        obs[OBJECTS] = req.objects
    return obs


# --------------------------------------------------------------------------------------
# The engine
# --------------------------------------------------------------------------------------


@dataclass
class GenerateResult:
    out_dir: Path
    planned: int
    requested: int  # teacher calls made by this run
    reused: int  # replies found in the journal
    stats: dict[str, Any]

    @property
    def dataset(self) -> Path:
        return self.out_dir / DATASET_FILE


def _run_signature(cfg: DataConfig, teacher: Teacher, plan: list[AnnotationRequest]) -> dict[str, Any]:
    import hashlib

    ids = hashlib.sha256("\n".join(r.id for r in plan).encode()).hexdigest()
    return {"teacher": teacher.name, "teacher_version": teacher.version, "prompt_version": cfg.prompt_version,
            "mix": cfg.mix, "seed": cfg.seed, "plan_sha256": ids, "planned": len(plan)}


class _RateLimiter:
    def __init__(self, per_s: float):
        self.period = 1.0 / per_s if per_s > 0 else 0.0
        self.next = time.monotonic()
        self.lock = threading.Lock()

    def wait(self) -> None:
        if not self.period:
            return
        with self.lock:
            now = time.monotonic()
            delay = self.next - now
            self.next = max(now, self.next) + self.period
        if delay > 0:
            time.sleep(delay)


def generate(
    sources: list[SourceTrajectory],
    out_dir: str | os.PathLike,
    cfg: DataConfig | None = None,
    *,
    teacher: Teacher | None = None,
    vocab: BehaviorVocab | None = None,
    progress: bool = True,
    retry_errors: bool = False,
    rate_limit: float = 0.0,
    fsync: bool = True,
) -> GenerateResult:
    """Annotate every planned sample not yet in the journal, then finalize the dataset.

    ``rate_limit``: at most this many teacher calls per second (0: unlimited), for API quotas.
    Raises ``SplitError`` (before any call) when a source is not from the train split.
    """
    cfg = cfg or DataConfig()
    vocab = vocab or BehaviorVocab()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    plan = plan_requests(sources, cfg)
    (out / "work").mkdir(exist_ok=True)
    lock_fh = open(out / "work" / ".lock", "w")
    try:
        fcntl.flock(lock_fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        raise RuntimeError(f"{out}: another generate run holds this folder") from None
    try:
        if teacher is None:
            teacher = build_teacher(cfg.teacher, prompt_version=cfg.prompt_version, cache_path=out / "work" / "teacher_cache.sqlite",
                                    qc=cfg.qc, behaviors=tuple(vocab))
        sig = _run_signature(cfg, teacher, plan)
        run_file = out / RUN_FILE
        if run_file.exists():
            old = json.loads(run_file.read_text(encoding="utf-8"))
            diff = sorted(k for k in sig if old.get(k) != sig[k])
            if diff:
                raise ResumeMismatch(f"{out}: its journal was made with different {diff} "
                                     f"({', '.join(f'{k}={old.get(k)!r}' for k in diff)}); use a new --out folder")
        else:
            atomic_write_text(run_file, json.dumps(sig, indent=1))
        save_plan(out, plan, cfg)
        done = Journal.read(out / JOURNAL)
        todo = [r for r in plan if r.id not in done or (retry_errors and done[r.id]["meta"].get("error"))]
        reused = len(plan) - len(todo)
        journal = Journal(out / JOURNAL, fsync=fsync)
        limiter = _RateLimiter(rate_limit)
        try:
            _annotate_all(todo, teacher, journal, limiter, progress, initial=reused, total=len(plan))
        finally:
            journal.close()
        stats = finalize(out, plan, cfg, vocab=vocab)
        return GenerateResult(out, len(plan), len(todo), reused, stats)
    finally:
        fcntl.flock(lock_fh, fcntl.LOCK_UN)
        lock_fh.close()


def _call(teacher: Teacher, req: AnnotationRequest, limiter: _RateLimiter) -> TeacherReply:
    limiter.wait()
    try:
        return teacher.annotate(req)
    except (OSError, ValueError, RuntimeError) as e:  # a teacher bug must not stop the run
        return TeacherReply("", {"teacher": getattr(teacher, "name", "?"), "error": f"{type(e).__name__}: {e}"})


def _annotate_all(todo: list[AnnotationRequest], teacher: Teacher, journal: Journal, limiter: _RateLimiter,
                  progress: bool, initial: int, total: int) -> None:
    from tqdm import tqdm

    bar = tqdm(total=total, initial=initial, desc="annotating", unit="sample", disable=not progress, dynamic_ncols=True)
    counts = {"ok": 0, "failed": 0}

    def record(req: AnnotationRequest, reply: TeacherReply) -> None:
        meta = dict(reply.meta)
        meta.setdefault("teacher", teacher.name)
        meta.setdefault("version", teacher.version)
        journal.append({"id": req.id, "text": reply.text, "meta": meta})
        counts["ok" if reply.ok else "failed"] += 1
        bar.update(1)
        bar.set_postfix(counts, refresh=False)

    workers = max(1, int(getattr(teacher, "concurrency", 1)))
    try:
        if workers == 1:
            for req in todo:
                record(req, _call(teacher, req, limiter))
            return
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="teacher") as pool:
            it = iter(todo)
            pending: dict[Future, AnnotationRequest] = {}
            for req in it:
                pending[pool.submit(_call, teacher, req, limiter)] = req
                if len(pending) >= 2 * workers:
                    break
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    record(pending.pop(fut), fut.result())
                for req in it:
                    pending[pool.submit(_call, teacher, req, limiter)] = req
                    if len(pending) >= 2 * workers:
                        break
    finally:
        bar.close()


def finalize(out_dir: str | os.PathLike, plan: list[AnnotationRequest], cfg: DataConfig, *, vocab: BehaviorVocab | None = None) -> dict[str, Any]:
    """QC every journaled reply, write the dataset, the rejects, the statistics and the review queue."""
    vocab = vocab or BehaviorVocab()
    out = Path(out_dir)
    entries = Journal.read(out / JOURNAL)
    verdicts = read_verdicts(out / VERDICTS)
    results: list[QCResult] = []
    records, rejected, queue = [], [], []
    for req in plan:
        e = entries.get(req.id)
        if e is None:
            continue  # not generated yet (an interrupted run): the next run fills it in
        res = check(req, e["text"], e["meta"], vocab=vocab, qc=cfg.qc, verdict=verdicts.get(req.id))
        results.append(res)
        if res.retained or res.failed_stage == "manual":
            obs = materialize_observation(req, out)
        if res.retained:
            rec = to_record(req, res, obs, e["meta"], cfg.prompt_version)
            records.append(rec)
            queue.append((rec, res))
        else:
            rejected.append({"id": req.id, "granularity": req.granularity, "stage": res.failed_stage, "reason": res.reason,
                             "detail": res.detail, "text": e["text"], "meta": e["meta"]})
            if res.failed_stage == "manual":
                rec = to_record(req, res, obs, e["meta"], cfg.prompt_version)
                queue.append((rec, res))
    write_records(out / DATASET_FILE, records)
    write_records(out / "rejected.jsonl", rejected)
    stats = statistics(results)
    stats["planned"] = len(plan)
    stats["generated"] = len(results)
    atomic_write_text(out / "stats.json", json.dumps(stats, indent=1))
    atomic_write_text(out / "stats.md", statistics_markdown(stats))
    write_review_queue(out, queue)
    return stats


def save_plan(out: Path, plan: list[AnnotationRequest], cfg: DataConfig) -> None:
    """Keep the plan and config so review import and ``finalize_dir`` need no trajectories."""
    from ..configuration import to_dict

    # the requests' fields are plain JSON values: read them as they are (asdict deep-copies each one)
    names = [f.name for f in fields(AnnotationRequest)]
    atomic_write_text(out / "work" / "plan.jsonl",
                      "".join(json.dumps({k: getattr(r, k) for k in names}, separators=(",", ":")) + "\n" for r in plan))
    atomic_write_text(out / "work" / "config.json", json.dumps(to_dict(cfg), indent=1))


def load_plan(out_dir: str | os.PathLike) -> tuple[list[AnnotationRequest], DataConfig]:
    from ..configuration import from_dict

    out = Path(out_dir)
    p = out / "work" / "plan.jsonl"
    if not p.exists():
        raise FileNotFoundError(f"{out}: not a data-engine output folder (no work/plan.jsonl)")
    plan = [AnnotationRequest(**d) for d in read_jsonl_values(p)]
    cfg = from_dict(DataConfig, json.loads((out / "work" / "config.json").read_text(encoding="utf-8")))
    return plan, cfg


def finalize_dir(out_dir: str | os.PathLike, vocab: BehaviorVocab | None = None) -> dict[str, Any]:
    """Redo QC and every output of a finished (or interrupted) run from its journal and verdicts."""
    plan, cfg = load_plan(out_dir)
    return finalize(out_dir, plan, cfg, vocab=vocab)


def import_verdicts(out_dir: str | os.PathLike, verdicts_file: str | os.PathLike, vocab: BehaviorVocab | None = None) -> dict[str, Any]:
    """Merge a reviewer's verdicts file into the folder (``review.merge_verdicts``) and redo QC. Returns the stats."""
    merge_verdicts(out_dir, verdicts_file)
    return finalize_dir(out_dir, vocab=vocab)


def load_sources(folders: Iterable[str | os.PathLike]) -> list[SourceTrajectory]:
    """Trajectory folders (each holding ``trajectory.json``), or parents of such folders."""
    out: list[SourceTrajectory] = []
    for f in folders:
        f = Path(f)
        if (f / "trajectory.json").exists():
            out.append(SourceTrajectory.load(f))
            continue
        subs = sorted(p.parent for p in f.glob("*/trajectory.json"))
        if not subs:
            raise FileNotFoundError(f"{f}: no trajectory.json in it or in its sub-folders")
        out.extend(SourceTrajectory.load(p) for p in subs)
    return out


__all__ = ["generate", "finalize", "load_sources", "GenerateResult", "Journal", "ResumeMismatch", "DATASET_FILE", "finalize_dir",
           "load_plan", "import_verdicts"]
