"""Manual verification (QC stage 4): a review queue as JSONL plus a static HTML page.

``OUT/review/queue.jsonl`` holds one item per sample that reached stage 4 (its frames, the
instruction, the reasoning and answer, the automatic verifier's verdict). ``index.html`` shows
the frames and the text, with accept / reject buttons that build a ``verdicts.jsonl`` to
download (no server needed). ``merge_verdicts`` checks such a file and merges it into
``OUT/review/verdicts.jsonl``; ``engine.import_verdicts`` does that and re-runs QC, so the
dataset and statistics reflect it (``engine.finalize`` applies the verdicts).

Verdict line: ``{"id": "...", "verdict": "accept" | "reject", "reason": "hallucination"}``.
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path
from typing import Any

from ..io import atomic_write_text, iter_jsonl, read_jsonl_values
from ..schema import parse_output, write_records

QUEUE = "review/queue.jsonl"
PAGE = "review/index.html"
VERDICTS = "review/verdicts.jsonl"


def write_review_queue(out_dir: str | os.PathLike, items: list[tuple[Any, Any]]) -> Path:
    """``items``: ``(CoTRecord, QCResult)`` pairs that reached the manual stage."""
    out = Path(out_dir)
    rows = []
    for rec, res in items:
        think, answer = parse_output(rec.output)
        rows.append({
            "id": rec.id, "granularity": rec.granularity, "instruction": rec.instruction,
            "frames": rec.observation.get("rgb", {}).get("paths", []), "reasoning": think, "answer": answer,
            "auto": {"verdict": "reject" if res.failed_stage == "manual" else "accept", "reason": res.reason, "detail": res.detail,
                     "by": res.manual},
        })
    write_records(out / QUEUE, rows)
    atomic_write_text(out / PAGE, render_html(rows))
    return out / QUEUE


_CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1100px}.item{border:1px solid #ccc;border-radius:6px;padding:.8em;margin:.8em 0}
.item.reject{background:#fff0f0}.item.accept{background:#f0fff0}img{height:96px;margin-right:4px;image-rendering:pixelated;border:1px solid #999}
.meta{color:#555;font-size:.85em}pre{white-space:pre-wrap;background:#f6f6f6;padding:.4em}button{margin-right:.5em}"""

# Record ids live in data- attributes only (HTML-escaped, never inside JavaScript source), read
# by this script from the clicked button's item.
_JS = """const V={};function mark(b){const e=b.closest('.item'),id=e.dataset.id,v=b.dataset.verdict;
const r=v==='reject'?(prompt('reason','hallucination')||'rejected by reviewer'):'';
V[id]={id:id,verdict:v,reason:r};e.className='item '+v;
document.getElementById('count').textContent=Object.keys(V).length}
function save(){const t=Object.values(V).map(x=>JSON.stringify(x)).join('\\n')+'\\n';const a=document.createElement('a');
a.href=URL.createObjectURL(new Blob([t],{type:'application/x-ndjson'}));a.download='verdicts.jsonl';a.click()}"""


def render_html(rows: list[dict[str, Any]]) -> str:
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>MobileVLA-CoT review</title>",
        f"<style>{_CSS}</style><script>{_JS}</script></head><body>",
        f"<h1>MobileVLA-CoT review queue ({len(rows)} samples)</h1>",
        "<p>Check that (i) the reasoning fits the instruction and the frames, (ii) the answer fits the reasoning and the "
        "history, (iii) nothing is hallucinated. Mark samples, then <button onclick='save()'>download verdicts.jsonl</button> "
        "(<span id='count'>0</span> marked) and run <code>mobilevla data review import --out DIR verdicts.jsonl</code>.</p>",
    ]
    for r in rows:
        rid = html.escape(r["id"], quote=True)
        imgs = "".join(f"<img src='../{html.escape(p, quote=True)}' alt='frame'>" for p in r["frames"])
        auto = r["auto"]
        auto_txt = f"automatic verifier: {auto['verdict']}" + (f" ({html.escape(str(auto['reason']))}: {html.escape(auto['detail'])})" if auto["reason"] else "")
        parts.append(
            f"<div class='item' data-id='{rid}'><div class='meta'>{rid} &middot; {html.escape(r['granularity'])} &middot; {auto_txt}</div>"
            f"<div>{imgs}</div><p><b>Instruction:</b> {html.escape(r['instruction'])}</p>"
            f"<p><b>Reasoning:</b> {html.escape(r['reasoning'])}</p><pre>{html.escape(r['answer'])}</pre>"
            "<button data-verdict='accept' onclick='mark(this)'>accept</button>"
            "<button data-verdict='reject' onclick='mark(this)'>reject</button></div>"
        )
    parts.append("</body></html>\n")
    return "\n".join(parts)


def read_verdicts(path: Path) -> dict[str, dict[str, Any]]:
    """id -> the last verdict given for it (``{"id", "verdict": accept|reject, "reason"}``).

    A missing file has none; a bad line raises ``ValueError`` naming ``FILE:LINE: field``."""
    out: dict[str, dict[str, Any]] = {}
    if not path.exists():
        return out
    for where, v in iter_jsonl(path):
        if not isinstance(v, dict) or not isinstance(v.get("id"), str):
            raise ValueError(f"{where}: id: missing or not a string")
        if v.get("verdict") not in ("accept", "reject"):
            raise ValueError(f"{where}: verdict: must be 'accept' or 'reject', got {v.get('verdict')!r}")
        out[v["id"]] = v
    return out


def merge_verdicts(out_dir: str | os.PathLike, verdicts_file: str | os.PathLike) -> Path:
    """Validate a verdicts file against the folder's queue and merge it into its verdicts file."""
    out = Path(out_dir)
    new = read_verdicts(Path(verdicts_file))  # raises ValueError naming file:line:field
    qpath = out / QUEUE
    queue_ids = {q["id"] for q in read_jsonl_values(qpath)} if qpath.exists() else set()
    unknown = sorted(set(new) - queue_ids)
    if unknown:
        raise ValueError(f"{verdicts_file}: {len(unknown)} id(s) are not in {qpath}: {unknown[:5]}")
    merged = read_verdicts(out / VERDICTS)
    merged.update(new)
    return atomic_write_text(out / VERDICTS, "".join(json.dumps(v, ensure_ascii=False) + "\n" for v in merged.values()))
