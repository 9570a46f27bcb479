"""Hostile ids in other people's files: every importer writes only under --out, with ids
turned into safe folder names, and the review page keeps record ids out of JavaScript."""

from __future__ import annotations

import json
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mobilevla.data.convert import import_authors_jsonl, import_quard_log
from mobilevla.data.review import render_html
from mobilevla.data.safepath import safe_name, safe_relpath, under
from mobilevla.trajectory import Trajectory


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*") if p.is_file()}


def test_safe_names():
    assert safe_name("r2r-7") == "r2r-7"  # ordinary ids are unchanged
    evil = safe_name("/../../../x")
    assert evil.startswith("x-") and "/" not in evil and ".." not in evil
    assert safe_name("a/b") != safe_name("a_b")  # a changed name carries a hash of the original
    assert safe_name("..").startswith("_-") and safe_name("quard-/../../x").startswith("quard-_x-")
    assert safe_relpath("../../../etc/passwd") == "etc/passwd" and safe_relpath("/abs/p.npy") == "abs/p.npy"
    assert safe_relpath("features/rgb.npy") == "features/rgb.npy"


def test_under_refuses_paths_outside(tmp_path):
    assert under(tmp_path, tmp_path / "a" / "b") == tmp_path / "a" / "b"
    with pytest.raises(ValueError, match="not under the output folder"):
        under(tmp_path / "out", tmp_path / "out" / ".." / "x")
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "link").symlink_to(tmp_path)
    with pytest.raises(ValueError, match="not under"):
        under(tmp_path / "out", tmp_path / "out" / "link" / "x")


def test_quard_log_with_a_hostile_episode_id_writes_only_under_out(tmp_path):
    log = tmp_path / "in" / "log"
    (log / "frames").mkdir(parents=True)
    rows = []
    for i in range(2):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(log / "frames" / f"{i}.png")
        rows.append({"episode_id": "/../../../x", "instruction": "go", "step": i, "rgb": f"frames/{i}.png",
                     "velocity": [0.2, 0.0, 0.0]})
    (log / "log.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    out = tmp_path / "deep" / "er" / "out"
    before = _files(tmp_path)
    folders = import_quard_log(log / "log.jsonl", out)
    written = _files(tmp_path) - before
    assert written and all(out.resolve() in p.resolve().parents for p in written), sorted(map(str, written))
    assert len(folders) == 1 and folders[0].parent == out and folders[0].name.startswith("quard-_x-")
    assert Trajectory.load(folders[0]).episode_id == "/../../../x"  # the id itself is kept in the data


def test_authors_import_with_climbing_paths_copies_under_out(tmp_path):
    src = tmp_path / "a" / "b" / "authors"
    src.mkdir(parents=True)
    np.save(tmp_path / "a" / "escape.npy", np.zeros((2, 4), np.float32))  # ../../escape.npy from the file
    rec = {"id": "s1", "split": "train", "granularity": "step", "instruction": "go",
           "observation": {"rgb": {"features": "../../escape.npy"}},
           "output": '<think>go</think><answer>{"velocity":[0.2,0.0,0.0],"behavior":"locomotion"}</answer>',
           "action": {"velocity": [0.2, 0.0, 0.0], "behavior": "locomotion"}}
    (src / "d.jsonl").write_text(json.dumps(rec) + "\n")
    out = tmp_path / "x" / "y" / "out"
    before = _files(tmp_path)
    n, problems = import_authors_jsonl(src / "d.jsonl", out)
    assert n == 1 and problems == []
    written = _files(tmp_path) - before
    assert all(out.resolve() in p.resolve().parents for p in written), sorted(map(str, written))
    got = json.loads((out / "mobilevla_cot.jsonl").read_text())
    assert got["observation"]["rgb"]["features"] == "obs/authors/escape.npy" and (out / "obs/authors/escape.npy").is_file()


class _Attrs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.attrs: list[tuple[str, str, str]] = []
        self.scripts: list[str] = []
        self._in_script = False

    def handle_starttag(self, tag, attrs):
        self._in_script = tag == "script"
        self.attrs += [(tag, k, v) for k, v in attrs]

    def handle_data(self, data):
        if self._in_script:
            self.scripts.append(data)


def test_review_page_keeps_ids_out_of_javascript():
    evil = "ep');alert(1);('"
    rows = [{"id": evil, "granularity": "step", "instruction": "go", "frames": [], "reasoning": "r", "answer": "a",
             "auto": {"verdict": "accept", "reason": "", "detail": "", "by": None}},
            {"id": "plain-1", "granularity": "nav", "instruction": "<b>go</b>", "frames": [], "reasoning": "r", "answer": "a",
             "auto": {"verdict": "accept", "reason": "", "detail": "", "by": None}}]
    page = render_html(rows)
    p = _Attrs()
    p.feed(page)
    handlers = {v for _, k, v in p.attrs if k.startswith("on")}
    assert handlers == {"save()", "mark(this)"}  # no handler holds data
    assert [v for _, k, v in p.attrs if k == "data-id"] == [evil, "plain-1"]  # the exact ids, read by the script
    assert not any("alert" in s or "plain-1" in s for s in p.scripts)
    assert "<b>go</b>" not in page  # text is escaped too
