"""The episode browser (`mobilevla eval browse`): built from real tiny evaluations (the forward
baseline, the oracle and a traced tiny checkpoint on the tiny suite), opened in headless Chromium,
every link and image checked, filtering and sorting exercised, a screenshot saved."""

from __future__ import annotations

import json
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest
from PIL import Image

from mobilevla.cli import main
from mobilevla.eval.browser import build_browser, episode_bev, failure_cause
from mobilevla.eval.episode_log import read_jsonl
from mobilevla.eval.runner import RunConfig, run_suite
from mobilevla.tasks.suites import generated_vln_episodes
from mobilevla.tasks.vln_suite import TINY, TINY_MAX_STEPS

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="headless Chromium not installed (Debian `chromium`; scripts/bootstrap.sh installs it)")
WALL = (60, 60, 60)


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory, lockstep_ckpt):
    """A demo-shaped folder: eval/forward-r2r-f0, eval/oracle-r2r-f0 (2 episodes each, no
    frames) and eval/model-decoder-r2r-f0 (2 steps of a tiny checkpoint, traced with frames)."""
    from mobilevla.eval.model_policy import run_checkpoint

    root = tmp_path_factory.mktemp("browse")
    eps = generated_vln_episodes("r2r", "val_unseen", 2, TINY, max_steps=TINY_MAX_STEPS, id_prefix="r2r-")
    run_suite(RunConfig(policy="forward", suite="r2r", split="val_unseen", out=str(root / "eval" / "forward-r2r-f0"), max_steps=30), episodes=eps)
    run_suite(RunConfig(policy="oracle", suite="r2r", split="val_unseen", out=str(root / "eval" / "oracle-r2r-f0")), episodes=eps)
    run_checkpoint(lockstep_ckpt, out=root / "eval" / "model-decoder-r2r-f0", episodes=eps, batch=2, max_steps=2, image_size=32)
    return root


class _Links(HTMLParser):
    """Every href / src, and the attributes of the episode tables' rows."""

    def __init__(self) -> None:
        super().__init__()
        self.refs: list[str] = []
        self.rows: list[dict[str, str | None]] = []
        self.body: dict[str, str | None] = {}
        self.count = ""
        self._in_count = False
        self._run = ""

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.refs += [v for k, v in attrs if k in ("href", "src") and v]
        if tag == "section":
            self._run = a.get("data-run") or ""
        if tag == "tr" and "data-outcome" in a:
            self.rows.append({**a, "run": self._run})
        if tag == "body":
            self.body = a
        self._in_count = a.get("id") == "count"

    def handle_data(self, data):
        if self._in_count:
            self.count += data


def parse(text: str) -> _Links:
    p = _Links()
    p.feed(text)
    return p


def chromium(tmp: Path, url: str, *args: str) -> str:
    r = subprocess.run([CHROMIUM, "--headless", "--disable-gpu", "--no-sandbox", f"--user-data-dir={tmp / 'chromium-profile'}",
                        *args, url], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def assert_resolves(page: Path, refs: list[str]) -> None:
    for ref in refs:
        target = (page.parent / unquote(urlsplit(ref).path)).resolve()
        assert target.is_file(), f"{page}: {ref} does not resolve ({target})"


def test_failure_causes_refine_stop_far_and_no_stop():
    far = [5.0, 4.5, 4.0]
    assert failure_cause({"success": True, "stopped": True, "geodesic_distances": [5.0, 1.0]}) is None
    assert failure_cause({"suite": "r2r", "stopped": True, "geodesic_distances": far}) == "stop_far"
    assert failure_cause({"suite": "r2r", "stopped": False, "geodesic_distances": [5.0, 2.5, 3.5]}) == "passed_no_stop"
    assert failure_cause({"suite": "r2r", "stopped": False, "geodesic_distances": far, "steps": 2, "collisions": 1}) == "blocked"
    assert failure_cause({"suite": "r2r", "stopped": False, "geodesic_distances": far, "steps": 2, "collisions": 0}) == "timeout"
    assert failure_cause({"suite": "quard", "geodesic_distances": far}) == "not_reached"
    assert failure_cause({"suite": "g1", "failure": "grasping", "geodesic_distances": far}) == "grasping"


def test_bev_draws_the_logged_scene_walls(evaluation, tmp_path):
    rec = read_jsonl(evaluation / "eval" / "forward-r2r-f0" / "episodes.jsonl")[0][1]
    assert rec["scene"]["seed"] >= 0 and rec["goal_xy"] and rec["collisions"] >= 0
    with_scene = np.asarray(Image.open(episode_bev(tmp_path / "a.png", rec, None)).convert("RGB")).astype(int)  # (H, W, 3)
    no_scene = np.asarray(Image.open(episode_bev(tmp_path / "b.png", {k: v for k, v in rec.items() if k != "scene"}, None)).convert("RGB")).astype(int)
    assert max(with_scene.shape[:2]) == 320
    wall = lambda a: int((np.abs(a - WALL).max(axis=2) <= 12).sum())  # noqa: E731 - pixels in the walls' grey
    assert wall(with_scene) > 1000 and wall(no_scene) < 50


@needs_chromium
def test_browser_renders_and_every_link_and_image_resolves(evaluation, tmp_path, capsys):
    assert main(["eval", "browse", str(evaluation)]) == 0
    res = json.loads(capsys.readouterr().out)
    index = evaluation / "episodes" / "index.html"
    assert res == {"index": str(index), "runs": 3, "episodes": 6}
    # the page as Chromium renders it (scripts run, images loaded)
    dom = parse(chromium(tmp_path, index.as_uri(), "--dump-dom"))
    assert dom.body.get("data-broken-images") == "0"
    assert len(dom.rows) == 6 and dom.count.strip() == "6 of 6 episodes shown"
    outcome = {(r["data-episode"], r["data-outcome"]) for r in dom.rows}
    assert ("r2r-1", "success") in outcome and ("r2r-1", "fail") in outcome  # the oracle's and the forward baseline's
    text = index.read_text()
    for run in ("forward-r2r-f0", "oracle-r2r-f0", "model-decoder-r2r-f0"):
        assert f"<h2>{run}</h2>" in text
    assert "SR</b> 100.0 [34.2, 100.0]" in text and "nDTW</b>" in text  # the oracle's SR with its Wilson interval
    pages = [r for r in dom.refs if r.endswith(".html")]
    thumbs = [r for r in dom.refs if r.endswith(".png")]
    assert len(set(pages)) == 6 and len(set(thumbs)) == 6
    assert_resolves(index, dom.refs)
    # every episode page: its BEV and (traced run) its frames resolve and load
    frames = 0
    for ref in sorted(set(pages)):
        page = index.parent / ref
        got = parse(chromium(tmp_path, page.as_uri(), "--dump-dom"))
        assert got.body.get("data-broken-images") == "0", page
        assert_resolves(page, got.refs)
        assert any(r.endswith(Path(ref).with_suffix(".png").name) for r in got.refs)  # the BEV beside the steps
        frames += sum("/traces/" in r for r in got.refs)
    assert frames >= 2  # the tiny checkpoint's ego frames
    shot = tmp_path / "index.png"
    chromium(tmp_path, index.as_uri(), f"--screenshot={shot}", "--window-size=1280,1600", "--hide-scrollbars")
    img = Image.open(shot)
    assert img.size == (1280, 1600) and len(np.unique(np.asarray(img.convert("L")))) > 16  # drawn, not blank


@needs_chromium
def test_filter_and_sort_from_the_address(evaluation, tmp_path):
    build_browser(evaluation)
    index = evaluation / "episodes" / "index.html"
    dom = parse(chromium(tmp_path, index.as_uri() + "#filter=success", "--dump-dom"))
    shown = [r for r in dom.rows if "hidden" not in r]
    assert shown and all(r["data-outcome"] == "success" for r in shown)
    assert dom.count.strip() == f"{len(shown)} of 6 episodes shown"
    dom = parse(chromium(tmp_path, index.as_uri() + "#filter=fail", "--dump-dom"))
    assert all(r["data-outcome"] == "fail" for r in dom.rows if "hidden" not in r)
    assert all("hidden" in r for r in dom.rows if r["data-outcome"] == "success")
    order = {}
    for key in ("final", "-final"):
        dom = parse(chromium(tmp_path, index.as_uri() + f"#filter=all&sort={key}", "--dump-dom"))
        for run in ("forward-r2r-f0", "oracle-r2r-f0", "model-decoder-r2r-f0"):
            finals = [float(r["data-final"]) for r in dom.rows if r["run"] == run]
            assert len(finals) == 2 and finals == sorted(finals, reverse=key.startswith("-")), (key, run)
            order[key, run] = [r["data-episode"] for r in dom.rows if r["run"] == run]
    assert any(order["final", run] != order["-final", run] for run in ("forward-r2r-f0", "oracle-r2r-f0"))


def test_browse_without_runs_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", "browse", str(tmp_path)]) == 2
    assert "no evaluation runs" in capsys.readouterr().err
