"""The experiments' one preset registry: ``ExperimentConfig`` and ``PRESETS``.

An ``ExperimentConfig`` is everything one run of the pipeline depends on: the episodes and the
expert's recording, the data engine's mix, every training stage's length and learning rate,
and the evaluation. ``mobilevla demo --experiment NAME`` runs one; the ablation harness
(``experiments.ablations``) runs every row of a paper table with one. Only the standard library
is imported here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields, replace
from typing import Any


@dataclass
class ExperimentConfig:
    name: str
    # episodes (train split) and the tiny VLN suite's shape
    vln_train: dict[str, int] = field(default_factory=lambda: {"r2r": 4})
    quard_train_per_task: int = 0
    g1_train_per_task: int = 0  # G1 trials per scenario and task (tasks.manipulation; 12 pairs)
    # 2-3 rooms, goals 5-9 m away: the goal is usually in another room, so that the 3 m success
    # radius is not reached by chance (with 1-2 rooms and 3.5-6 m, forward-only scored SR 0.21 and
    # random 0.17 on 24 val_unseen episodes; with these settings 0.12 and 0.00)
    min_rooms: int = 2
    max_rooms: int = 3
    min_geodesic_m: float = 5.0
    max_geodesic_m: float = 9.0
    vln_max_steps: int = 100  # 25 s at 4 Hz; the expert needs 25-45 steps
    # DART noise injection into the expert rollouts (sim.expert.Perturbation.rate; 0: off)
    expert_perturb: float = 0.0
    # G1 trials: chance per walking decision of a premature reach the plan walks on from
    # (data.simsource.ExpertOptions.g1_reach_perturb; 0: off)
    expert_g1_reach_perturb: float = 0.0
    # VLN expert stops once the goal landmark is in view this close and ahead (None: on arrival only)
    expert_visible_stop_m: float | None = None
    # the expert's final turn toward the goal object, as a fraction of the turn rate limit
    expert_face_turn_frac: float = 1.0
    # extra views of each VLN stop from other poses near the goal (sim.expert.StopViews; 0: none),
    # out to expert_visible_stop_m (2 m when that is None)
    expert_stop_views: int = 0
    # hard negatives for that stop: views of other objects close ahead, labelled with the
    # expert's move there (sim.expert.DecoyViews; 0: none)
    expert_decoy_views: int = 0
    # a folder of expert recordings that runs share (each training episode recorded once per
    # expert setting, under <store>/expert-<settings key>/; a larger run records only the episodes
    # a smaller one has not); None: in the run's own trajectories folder
    trajectory_store: str | None = None
    image_size: int = 64
    # data engine: per-trajectory granularity weights (every step of every trajectory is used)
    mix: dict[str, float] = field(default_factory=lambda: {"episode": 1.0, "step": 40.0, "nav": 6.0})
    # what step / nav rationales may state (data.step_facts): observable | privileged
    step_facts: str = "observable"
    # what the policy perceives (model.perception): sensors, or object_list, the diagnosis variant
    # that reads the simulator's object list instead of its RGB frames (data.object_list)
    perception: str = "sensors"
    # the template teacher's goal-check layout (data.TeacherConfig.goal_check)
    goal_check: bool = False
    # the template teacher claims the goal in view only this close, in metres
    # (data.TeacherConfig.goal_claim_range_m; None: wherever the simulator lists it, out to 6 m)
    goal_claim_range_m: float | None = None
    # the template teacher opens each step / nav rationale with the instruction's sentence being
    # carried out (data.TeacherConfig.instruction_part; "Now: turn left at the white shelf.")
    instruction_part: bool = False
    # a G1 step / nav rationale's goal is its phase's furniture: the support of the object to pick
    # up, then the one it goes to (data.DataConfig.g1_phase_goals)
    g1_phase_goals: bool = False
    # granularities whose rationale the training data keeps (None: all; []: the paper's No-CoT,
    # every rationale replaced by one constant sentence, answers and action targets unchanged)
    cot_granularities: list[str] | None = None
    # training
    # vision pretraining of the tiny encoders before SFT (train.vision_pretrain; 0: off, the
    # encoders then start from random weights and learn through the language loss only)
    vision_pretrain_steps: int = 0
    vision_pretrain_batch: int = 32
    sft_long_steps: int = 4
    sft_action_steps: int = 8
    batch_size: int = 8
    # The paper's 2e-4 is for LoRA on a pretrained 8B backbone; a backbone trained from scratch
    # learns far faster at 1e-3 (measured: L_CoT 1.65 -> 0.56 after 400 SFT-2 steps, and only
    # then does greedy reasoning stop looping)
    sft_lr: float = 1e-3
    # SFT stage 2 sees each step record at a phase change other than a stop (the start of unload
    # or crawl, reach after walking, ...; train.data.phase_change_records) this many times per epoch
    phase_repeat: int = 1
    # both SFT stages weigh the goal claim's deciding token this many times in L_CoT
    # (sft.goal_claim_weight; 1: the plain mean)
    goal_claim_weight: float = 1.0
    # DAgger (eval.rollouts): after SFT stage 2, ``dagger_rounds`` rounds of rolling the current
    # policy out on the first ``dagger_episodes`` training episodes, labelling every visited state
    # with the expert (round r executes the expert's command with probability dagger_beta ** r,
    # VLN-CE's schedule), and ``dagger_steps`` more SFT stage 2 steps on the aggregated data;
    # ``dagger_g1_per_task``: also the first that many G1 training trials of each scenario and task
    # (labelled by the plan's oracle; ``dagger_episodes=0`` then rolls out on G1 alone)
    dagger_rounds: int = 0
    dagger_episodes: int = 200
    dagger_g1_per_task: int = 0
    dagger_beta: float = 0.5
    dagger_steps: int = 1000
    grpo_steps: int = 2
    grpo_generations: int = 4
    grpo_inputs: int = 2
    grpo_lr: float = 1e-5
    max_new_tokens: int = 160
    bf16: bool = False  # bf16 autocast measured 3-4x slower than fp32 on the shared 2-core CPU
    model_overrides: list[str] = field(default_factory=list)
    # evaluation: headline numbers come from the test split (its scenes are disjoint from train
    # and from val_unseen, on which choices are made); ``folds`` disjoint episode sets
    eval_split: str = "test"
    folds: int = 1  # disjoint episode sets, policy seeds 0..folds-1
    eval_episodes: int = 2  # per fold, R2R-style
    rxr_episodes: int = 0
    quard_per_task: int = 0  # QUARD episodes per task (baselines; the model too with quard_model)
    quard_model: bool = False  # the demo trains on VLN only, so by default the model is not run on QUARD
    g1_per_task: int = 0  # G1 trials per task (baselines; the model too with g1_model)
    g1_model: bool = False
    model_max_steps: int | None = 8  # cap the model's steps (smoke); None: the suite's budget
    interfaces: tuple[str, ...] = ("decoder", "parsing")
    parsing_folds: int = 1  # the parsing interface is evaluated on the first folds only (time)
    # worker processes for the simulator stages. None: the expert's recordings and the baselines'
    # evaluation use one process per core (an episode's files and outcome do not depend on which
    # process plays it), and the model's evaluation and DAgger rollouts stay in this process, whose
    # torch threads already keep a 2-core machine busy (two processes of one thread measured no
    # faster: 108 s against 112 s for 64 episodes); N: every simulator stage in N processes
    workers: int | None = None
    eval_batch: int = 16  # episodes played in lockstep by one batched model call per step
    html_pages: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        from ..schema.objects import PERCEPTIONS

        if self.perception not in PERCEPTIONS:
            raise ValueError(f"experiment field perception must be one of {list(PERCEPTIONS)}, got {self.perception!r}")
        from ..data.config import check_goal_claim_range

        check_goal_claim_range(self.goal_claim_range_m, "experiment field goal_claim_range_m")
        if self.dagger_episodes < 0 or self.dagger_g1_per_task < 0:
            raise ValueError(f"experiment fields dagger_episodes and dagger_g1_per_task must be >= 0, got "
                             f"{self.dagger_episodes} and {self.dagger_g1_per_task}")
        if self.dagger_rounds > 0 and self.dagger_episodes == 0 and self.dagger_g1_per_task == 0:
            raise ValueError("experiment field dagger_rounds > 0 needs dagger_episodes or dagger_g1_per_task > 0")
        if not 0.0 <= self.expert_g1_reach_perturb <= 1.0:
            raise ValueError(f"experiment field expert_g1_reach_perturb must be in [0, 1], got {self.expert_g1_reach_perturb}")
        if self.workers is not None and int(self.workers) < 1:
            raise ValueError(f"experiment field workers must be >= 1 or null, got {self.workers!r}")

    def stage_workers(self, stage: str) -> int:
        """Processes for a simulator stage: ``"sim"`` (the expert's recordings, the baselines) or
        ``"model"`` (the model's evaluation, DAgger rollouts); see the field ``workers``."""
        if stage not in ("sim", "model"):
            raise ValueError(f"stage must be 'sim' or 'model', got {stage!r}")
        if self.workers is not None:
            return int(self.workers)
        import os

        return max(1, os.cpu_count() or 1) if stage == "sim" else 1


# The experiments' model is the tiny config preset (hidden 128, 2 layers, 1.4M parameters), with
# the history as the executed commands and the step index (model.history_format=nav_step: ~30
# instead of ~230 prompt tokens, so SFT steps take half the time, and the model knows how long it
# has been walking; without the index study scores 33.7 against 43.2 on val_unseen, p = 3.4e-5,
# docs/experiments/2026-12-22-history-without-step-index.md). sft.stop_repeat=3 measured no better: the policy stops too often already
# (docs/experiments/2026-12-13-development-log.md).
DEMO_MODEL = ["model.history_format=nav_step"]

PRESETS: dict[str, ExperimentConfig] = {
    "smoke": ExperimentConfig(
        name="smoke", vln_train={"r2r": 3}, sft_long_steps=2, sft_action_steps=4, batch_size=4, grpo_steps=1,
        grpo_generations=2, grpo_inputs=1, max_new_tokens=24, model_overrides=list(DEMO_MODEL), folds=1, eval_episodes=2,
        model_max_steps=4, html_pages=2, vision_pretrain_steps=4, vision_pretrain_batch=8,
        dagger_rounds=1, dagger_episodes=2, dagger_steps=2,
    ),
    "quick": ExperimentConfig(
        name="quick",
        # 400 train episodes: 400 distinct instructions, and a seed spread of 2.4 SR points
        # (9.8 with 144 episodes; docs/experiments/2026-12-13-development-log.md)
        vln_train={"r2r": 400},
        expert_perturb=0.08,
        # the stop made visual (docs/experiments/2026-12-13-development-log.md): the expert stops
        # once the goal object is in view within 2 m, each stop is also recorded from 4 other
        # poses, and the tiny encoders are pretrained on the simulator's object labels before SFT
        expert_visible_stop_m=2.0,
        expert_stop_views=4,
        # 2400 vision pretraining steps, not 800: seed-mean SR 26.8 against 17.8 on the first 200
        # val_unseen episodes, exact McNemar on the 600 (seed, episode) pairs 101 / 47, p = 1e-5
        # (docs/experiments/2026-12-17-longer-vision-pretraining.md; retrained on 2026-12-23 with
        # the same result, docs/experiments/2026-12-23-quick-with-2400-vision-steps-three-seeds.md);
        # the training stages then take 11-13 min on an idle 2-core machine
        vision_pretrain_steps=2400,
        # every step / nav rationale opens with the instruction's sentence being carried out
        # ("Now: turn left at the black counter."): seed-mean SR 36.5 against 26.8 on the first 200
        # val_unseen episodes, exact McNemar on the 600 pairs 131 / 73, p = 6e-5
        # (docs/experiments/2026-12-23-instruction-part-rationale.md)
        instruction_part=True,
        sft_long_steps=200,
        sft_action_steps=2000,
        batch_size=8,
        grpo_steps=20,
        grpo_generations=4,
        grpo_inputs=2,
        max_new_tokens=160,
        model_overrides=list(DEMO_MODEL),
        # one set of 200 test episodes: enough to see about 10 SR points with a paired test
        # (the parsing interface is an ablation row, `mobilevla eval ablation action_interface`)
        folds=1,
        eval_episodes=200,
        interfaces=("decoder",),
        rxr_episodes=0,
        quard_per_task=2,
        g1_per_task=1,
        model_max_steps=None,
        eval_batch=32,
        html_pages=6,
    ),
}

# The longer recipe (at most 2 hours on 2 cores, stage times summed): quick with SFT stage 2
# three times as long (6000 steps instead of 2000), chosen on val_unseen over three training
# seeds by a rule written before its runs (quick's 2400 vision pretraining steps were chosen the
# same way, first for this recipe); SFT stage 2 at 4000 steps: 37.0
# against 26.8, p = 1e-5 (docs/experiments/2026-12-18-longer-action-sft.md); at 6000 steps: 43.2
# against 37.0, p = 0.007 (docs/experiments/2026-12-18-sft-stage2-6000.md); 12000 steps gave no
# more (43.7 against 43.2, p = 0.89; docs/experiments/2026-12-18-sft-stage2-12000.md), and a
# backbone of hidden 256 was worse (35.7 against 43.2, p = 0.002;
# docs/experiments/2026-12-18-wider-backbone.md). DAgger
# (dagger_rounds) stays available; one round on this recipe showed no difference over three
# seeds (41.8 against 43.2, p = 0.62; docs/experiments/2026-12-21-dagger-on-study.md), nor
# did 4800 vision pretraining steps (41.0 against 43.2, p = 0.37;
# docs/experiments/2026-12-21-vision-pretraining-4800.md), nor the goal claim's token weighted
# ten times in L_CoT (goal_claim_weight=10: 39.3 against 43.2, p = 0.12;
# docs/experiments/2026-12-21-goal-claim-weight.md), nor the goal claimed in view only within 3 m
# (goal_claim_range_m=3: 40.7 against 43.2, p = 0.30; docs/experiments/2026-12-21-goal-claim-range.md),
# nor a backbone of 4 layers instead of 2 (38.5 against 43.2, p = 0.051;
# docs/experiments/2026-12-21-deeper-backbone.md), nor a stop obeyed only when confirmed one step
# later (model.stop_confirmations=1, decoding only: 41.8 against 43.2, p = 0.35;
# docs/experiments/2026-12-22-stop-confirmation.md), nor the history without the step index
# (model.history_format=nav: 33.7 against 43.2, p = 3.4e-5, worse;
# docs/experiments/2026-12-22-history-without-step-index.md), nor a turn on the spot kept in its
# direction (model.turn_commitment=true, decoding only: 43.0 against 43.2, p = 1;
# docs/experiments/2026-12-22-turn-commitment.md), nor the two RGB frames one second apart
# (model.rgb_frame_stride=4: 44.3 against 43.2, p = 0.65;
# docs/experiments/2026-12-22-frames-one-second-apart.md).
# With quick's instruction part (every step rationale opens with the sentence being carried out):
# 50.5 against 43.2, p = 0.0023 (docs/experiments/2026-12-23-instruction-part-rationale.md).
PRESETS["study"] = replace(PRESETS["quick"], name="study", sft_action_steps=6000)

# quick's model and settings at about 40% of its training (48 train episodes, 800 vision
# pretraining and 800 SFT-2 steps, the rationale without the instruction part, as its tables were
# measured), without the QUARD / G1 baselines and the HTML pages: the ablation tables' middle size
PRESETS["medium"] = replace(PRESETS["quick"], name="medium", vln_train={"r2r": 48}, vision_pretrain_steps=800, instruction_part=False, sft_long_steps=120,
                            sft_action_steps=800, quard_per_task=0, g1_per_task=0, html_pages=0)

# One policy for every task family and both embodiments: study's recipe on its 400 R2R-style
# episodes plus 100 RxR-style ones, 25 episodes of each QUARD task and 10 trials of each G1
# scenario and task (about twice study's step records, with 4000 SFT stage-2 steps); the one
# checkpoint is scored on R2R-style and RxR-style (200 test episodes each), QUARD (25 per task)
# and G1 (10 trials per task) beside random, forward-only and the oracle on the same episodes
PRESETS["multitask"] = replace(PRESETS["study"], name="multitask", vln_train={"r2r": 400, "rxr": 100}, quard_train_per_task=25,
                               g1_train_per_task=10, sft_long_steps=400, sft_action_steps=4000, rxr_episodes=200,
                               quard_per_task=25, quard_model=True, g1_per_task=10, g1_model=True,
                               instruction_part=False)  # as measured; QUARD and G1 instructions have no route sentences

# multitask at test size: every task family in training and evaluation, a few episodes each
PRESETS["multitask-smoke"] = replace(PRESETS["smoke"], name="multitask-smoke", vln_train={"r2r": 2, "rxr": 1},
                                     quard_train_per_task=1, g1_train_per_task=1, dagger_rounds=0, eval_episodes=1,
                                     rxr_episodes=1, quard_per_task=1, quard_model=True, g1_per_task=1, g1_model=True,
                                     html_pages=0)

DESCRIPTIONS = {
    "smoke": "the test-sized run, under 3 min",
    "quick": "the default, the main run: 400 training episodes, 200 test episodes",
    "study": "quick with 6000 SFT-2 steps instead of 2000, at most 2 h",
    "medium": "quick with 48 training episodes, 800 vision pretraining and 800 SFT-2 steps, for the ablation tables",
    "multitask": "study on R2R, RxR, QUARD and G1 together, scored on all four suites",
    "multitask-smoke": "multitask at test size",
}


def experiment_help(names=None) -> str:
    """``smoke: ...; quick: ...``: the named experiments with their descriptions (argparse help)."""
    return "; ".join(f"{n}: {DESCRIPTIONS.get(n, '')}" for n in (names or PRESETS))


def add_experiment_argument(p, default: str) -> None:
    """``--experiment NAME`` (a registered experiment) into ``args.experiment``; ``--preset``
    is its former name (``--preset`` names a config preset everywhere else)."""
    from ..configuration import DeprecatedAlias

    p.add_argument("--experiment", choices=sorted(PRESETS), default=default, help=experiment_help())
    p.add_argument("--preset", dest="experiment", choices=sorted(PRESETS), action=DeprecatedAlias, new="--experiment")


def get_experiment(name: str) -> ExperimentConfig:
    """The registered experiment ``name``; an unknown name is a ValueError naming the closest one."""
    if name not in PRESETS:
        import difflib

        near = difflib.get_close_matches(name, list(PRESETS), n=1)
        raise ValueError(f"unknown experiment {name!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
                         + f"; known: {sorted(PRESETS)}")
    return PRESETS[name]


def override_experiment(cfg: ExperimentConfig, items: list[str], prog: str = "mobilevla demo") -> ExperimentConfig:
    """``FIELD=VALUE`` items applied to an experiment (VALUE parsed as JSON, else a string); an
    unknown field exits with a message naming the closest one."""
    names = {f.name for f in fields(ExperimentConfig)}
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or key not in names or key == "name":
            import difflib

            near = difflib.get_close_matches(key, sorted(names), n=1)
            raise SystemExit(f"{prog}: {item!r}: unknown experiment field {key!r}"
                             + (f"; did you mean {near[0]!r}?" if near else ""))
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
        if isinstance(getattr(cfg, key), tuple) and isinstance(val, list):
            val = tuple(val)
        changes[key] = val
    try:
        return replace(cfg, **changes)
    except ValueError as e:
        raise SystemExit(f"{prog}: {e}") from None


__all__ = ["ExperimentConfig", "PRESETS", "DEMO_MODEL", "DESCRIPTIONS", "experiment_help", "add_experiment_argument", "get_experiment",
           "override_experiment"]
