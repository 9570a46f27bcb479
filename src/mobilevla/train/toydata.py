"""A fixed, tiny MobileVLA-CoT dataset with real observation files, for smoke runs, tests
and benchmarks (no simulator needed).

Each instruction family maps to one action, so the mapping is learnable in a few hundred
steps: the reasoning names what to do and the answer carries the action. Observations are
small real files: RGB ``.png`` frames and metric depth ``.npy`` arrays, tinted per family so
that the observation also carries the signal.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ..schema import CoTRecord, format_output, format_step_answer, write_records
from ..types import TaskAction

# (instruction, reasoning, action, nav answer)
FAMILIES: tuple[tuple[str, str, TaskAction, str], ...] = (
    ("Walk forward to the chair.", "The chair is straight ahead. Walk forward.", TaskAction(0.3, 0.0, 0.0, "locomotion"), "move forward 75 cm"),
    ("Turn left toward the door.", "The door is on the left. Turn left in place.", TaskAction(0.0, 0.0, 0.5, "locomotion"), "turn left 30 degrees"),
    ("Turn right toward the window.", "The window is on the right. Turn right in place.", TaskAction(0.0, 0.0, -0.5, "locomotion"), "turn right 30 degrees"),
    ("Stop at the sofa.", "The sofa is reached. Stop moving.", TaskAction(0.0, 0.0, 0.0, "stop"), "stop"),
    ("Crawl under the table.", "The table is low ahead. Crawl forward under it.", TaskAction(0.2, 0.0, 0.0, "crawl"), "move forward 50 cm"),
    ("Sidestep left past the box.", "The box blocks the way. Step to the left.", TaskAction(0.0, 0.25, 0.0, "locomotion"), "turn left 15 degrees"),
)
TINTS = ((200, 60, 60), (60, 200, 60), (60, 60, 200), (200, 200, 60), (200, 60, 200), (60, 200, 200))


def _write_obs(root: Path, name: str, family: int, rng: np.random.Generator, size: int) -> dict:
    from PIL import Image

    (root / "rgb").mkdir(parents=True, exist_ok=True)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    noise = rng.integers(0, 40, size=(size, size, 3))
    img = np.clip(np.asarray(TINTS[family])[None, None, :] + noise, 0, 255).astype(np.uint8)
    Image.fromarray(img).save(root / "rgb" / f"{name}.png")
    depth = (1.0 + family * 0.5 + rng.random((size, size)) * 0.1).astype(np.float32)  # metres
    np.save(root / "depth" / f"{name}.npy", depth, allow_pickle=False)
    return {"rgb": {"paths": [f"rgb/{name}.png"]}, "depth": {"paths": [f"depth/{name}.npy"]}}


def make_toy_dataset(
    root: str | os.PathLike, *, per_family: int = 2, seed: int = 0, image_size: int = 32, families: int | None = None
) -> dict[str, Path]:
    """Write ``root/step.jsonl`` (step records) and ``root/long.jsonl`` (episode + nav records).

    Returns ``{"step": path, "long": path}``. Deterministic in ``seed``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    fams = FAMILIES[: families or len(FAMILIES)]
    steps, longs = [], []
    for f, (instr, why, action, nav) in enumerate(fams):
        for k in range(per_family):
            name = f"f{f}-{k}"
            obs = _write_obs(root, name, f, rng, image_size)
            steps.append(
                CoTRecord(
                    id=f"step-{name}", split="train", granularity="step", instruction=instr, observation=obs,
                    output=format_output(why, format_step_answer(action)), action=action, step_index=k,
                )
            )
            longs.append(
                CoTRecord(
                    id=f"nav-{name}", split="train", granularity="nav", instruction=instr, observation=obs,
                    output=format_output(why, nav), nav_action=nav,
                )
            )
        longs.append(
            CoTRecord(
                id=f"episode-f{f}", split="train", granularity="episode", instruction=instr,
                observation=_write_obs(root, f"ep{f}", f, rng, image_size),
                output=format_output(f"{why} Then the goal is reached.", f"{nav}, then stop"),
            )
        )
    paths = {"step": root / "step.jsonl", "long": root / "long.jsonl"}
    write_records(paths["step"], steps)
    write_records(paths["long"], longs)
    return paths


def corpus() -> list[str]:
    """Texts to train the tiny preset's tokenizer on (instructions, reasoning, answers)."""
    out = []
    for instr, why, action, nav in FAMILIES:
        out += [instr, format_output(why, format_step_answer(action)), format_output(why, nav)]
    return out


__all__ = ["FAMILIES", "make_toy_dataset", "corpus"]
