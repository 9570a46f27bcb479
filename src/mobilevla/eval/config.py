"""Evaluation configuration (owned by ``mobilevla.eval``)."""

from __future__ import annotations

from dataclasses import dataclass

EVAL_SUITES = ("r2r", "rxr", "quard", "g1")


@dataclass
class EvalConfig:
    suite: str = "r2r"  # r2r | rxr | quard | g1
    split: str = "val_unseen"
    episodes: int = 20  # VLN episodes; QUARD episodes per task (paper: 25); G1 trials per task (paper: 10)
    workers: int = 1
    action_interface: str = "decoder"  # decoder | parsing
    success_distance_m: float = 3.0
    dtw: str = "exact"  # exact | fast (VLN-CE's default is fast, fastdtw radius 1)
    policy: str = "oracle"  # oracle | random | forward | a registered name (eval.baselines.register_policy)
    seed: int = 0
    data: str | None = None  # an R2R-CE / RxR-CE episode file or folder instead of generated episodes
    max_steps: int | None = None  # None: the suite's own limit (VLN 500; QUARD the task's time limit)

    def __post_init__(self) -> None:
        if self.suite not in EVAL_SUITES:
            raise ValueError(f"eval.suite must be one of {list(EVAL_SUITES)}, got {self.suite!r}")
        if self.dtw not in ("exact", "fast"):
            raise ValueError(f"eval.dtw must be exact or fast, got {self.dtw!r}")
        if self.episodes < 1 or self.workers < 1:
            raise ValueError("eval.episodes and eval.workers must be >= 1")
