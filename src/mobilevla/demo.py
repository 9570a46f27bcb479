"""``mobilevla demo [--preset smoke|quick] [--out DIR]``: the whole pipeline, end to end.

Stages (each resumable: a finished stage leaves ``<stage dir>/DONE.json`` and is skipped when
the command is run again; the training stages also resume from their own checkpoints)::

    1 episodes   tiny R2R-style episodes (2-3 rooms, goals 5-9 m away; QUARD episodes too
                 with ``quard_train_per_task``), train split; the simulator's expert rolls them out
    2 data       the CoT data engine (template teacher -> 4-stage QC) -> MobileVLA-CoT JSONL
    3 vision     vision pretraining of the tiny RGB / depth encoders on the expert's object
                 labels (train.vision_pretrain; ``vision_pretrain_steps=0`` skips it)
    4 sft-long   SFT stage 1 (episode + nav records, L_CoT)
    5 sft-action SFT stage 2 (step records, L_CoT + L_loc + L_beh, the action decoder)
    6 grpo       offline GRPO from the stage-2 checkpoint (decoder frozen)
    7 eval       closed-loop evaluation on val_unseen: the trained policy (learned decoder
                 and deterministic parsing) beside the random, forward-only and oracle
                 baselines, over ``folds`` disjoint episode sets (seeds 0..folds-1)
    8 report     report.md, metrics.json, BEV maps, per-episode HTML pages

Everything is seeded; the resolved configuration is written to ``DIR/demo_config.json``.
``smoke`` is the test-sized run (under 3 minutes on 2 cores); ``quick`` (the default) is the
README's main command. Only the standard library is imported at module level (torch, mujoco and
the rest load inside the handler).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable

# --------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------


@dataclass
class DemoPreset:
    name: str
    # episodes (train split) and the tiny VLN suite's shape
    vln_train: dict[str, int] = field(default_factory=lambda: {"r2r": 4})
    quard_train_per_task: int = 0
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
    image_size: int = 64
    # data engine: per-trajectory granularity weights (every step of every trajectory is used)
    mix: dict[str, float] = field(default_factory=lambda: {"episode": 1.0, "step": 40.0, "nav": 6.0})
    # what step / nav rationales may state (data.step_facts): observable | privileged
    step_facts: str = "observable"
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
    # DAgger (eval.rollouts): after SFT stage 2, ``dagger_rounds`` rounds of rolling the current
    # policy out on the first ``dagger_episodes`` training episodes, labelling every visited state
    # with the expert (round r executes the expert's command with probability dagger_beta ** r,
    # VLN-CE's schedule), and ``dagger_steps`` more SFT stage 2 steps on the aggregated data
    dagger_rounds: int = 0
    dagger_episodes: int = 200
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
    workers: int = 1
    eval_batch: int = 16  # episodes played in lockstep by one batched model call per step
    html_pages: int = 4
    seed: int = 0


# The demo's model is the tiny preset (hidden 128, 2 layers, 1.4M parameters), with the history
# as the executed commands and the step index (model.history_format=nav_step: ~30 instead of
# ~230 prompt tokens, so SFT steps take half the time, and the model knows how long it has been
# walking). (sft.stop_repeat=3 measured no better: the policy stops too often already;
# docs/experiments/2026-12-13-development-log.md.)
DEMO_MODEL = ["model.history_format=nav_step"]

PRESETS: dict[str, DemoPreset] = {
    "smoke": DemoPreset(
        name="smoke", vln_train={"r2r": 3}, sft_long_steps=2, sft_action_steps=4, batch_size=4, grpo_steps=1,
        grpo_generations=2, grpo_inputs=1, max_new_tokens=24, model_overrides=list(DEMO_MODEL), folds=1, eval_episodes=2,
        model_max_steps=4, html_pages=2, vision_pretrain_steps=4, vision_pretrain_batch=8,
        dagger_rounds=1, dagger_episodes=2, dagger_steps=2,
    ),
    "quick": DemoPreset(
        name="quick",
        # 400 train episodes (144 before): 400 distinct instructions, and a seed spread of 2.4 SR
        # points instead of 9.8 (docs/experiments/2026-12-13-development-log.md)
        vln_train={"r2r": 400},
        expert_perturb=0.08,
        # the stop made visual (docs/experiments/2026-12-13-development-log.md): the expert stops once the goal
        # object is in view within 2 m, each stop is also recorded from 4 other poses, and the
        # tiny encoders are pretrained on the simulator's object labels before SFT
        expert_visible_stop_m=2.0,
        expert_stop_views=4,
        vision_pretrain_steps=800,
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


# The longer recipe (at most 2 hours on 2 cores, stage times summed): the quick preset plus one
# round of DAgger on its training episodes (eval.rollouts; docs/training.md)
PRESETS["study"] = replace(PRESETS["quick"], name="study", dagger_rounds=1, dagger_episodes=100, dagger_beta=0.5,
                           dagger_steps=500)


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(name, help="the whole pipeline on the embedded tiny default (resumable)",
                              description="Simulator episodes -> CoT data engine -> SFT stage 1 and 2 -> GRPO -> "
                              "closed-loop evaluation -> report. Re-running skips finished stages.")
    p.add_argument("--preset", choices=sorted(PRESETS), default="quick", help="smoke (< 3 min) | quick (default, <= 20 min) | study (quick + DAgger, <= 2 h)")
    p.add_argument("--out", default=None, help="run folder (default runs/demo-<preset>)")
    p.add_argument("--seed", type=int, default=None, help="training seed (default 0)")
    p.add_argument("--workers", type=int, default=None, help="evaluation worker processes")
    p.add_argument("--quiet", action="store_true", help="no per-step progress bars")
    p.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                   help="change a preset field, e.g. --override dagger_rounds=1 (JSON values; repeatable)")
    p.add_argument("--shared", default=None, help="folder for the stage folders (default --out): runs that share stages share them")
    p.add_argument("--train-only", action="store_true", help="stop after training; print the checkpoint")
    from .executor import add_cli_arguments

    add_cli_arguments(p)  # --executor local|ray [--address ...]: where the evaluation and rollouts run
    p.set_defaults(func=_cmd_demo)
    return p


def override_preset(preset: DemoPreset, items: list[str]) -> DemoPreset:
    """``FIELD=VALUE`` items applied to a preset (VALUE parsed as JSON, else a string)."""
    names = {f.name for f in fields(DemoPreset)}
    changes: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or key not in names or key == "name":
            import difflib

            near = difflib.get_close_matches(key, sorted(names), n=1)
            raise SystemExit(f"mobilevla demo: --override {item!r}: unknown preset field {key!r}"
                             + (f"; did you mean {near[0]!r}?" if near else ""))
        try:
            val = json.loads(raw)
        except json.JSONDecodeError:
            val = raw
        if isinstance(getattr(preset, key), tuple) and isinstance(val, list):
            val = tuple(val)
        changes[key] = val
    return replace(preset, **changes)


def _cmd_demo(args: argparse.Namespace) -> int:
    preset = PRESETS[args.preset]
    if args.seed is not None:
        preset = replace(preset, seed=args.seed)
    if args.workers is not None:
        preset = replace(preset, workers=args.workers)
    preset = override_preset(preset, args.override)
    from .executor import from_cli

    executor = from_cli(args)
    out = Path(args.out or f"runs/demo-{preset.name}")
    if args.train_only:
        os.environ.setdefault("MUJOCO_GL", "egl")
        out.mkdir(parents=True, exist_ok=True)
        (out / "demo_config.json").write_text(json.dumps({"preset": asdict(preset)}, indent=1), encoding="utf-8")
        _, ckpt = Pipeline(preset, out, progress=not args.quiet, shared=args.shared, executor=executor).train()
        (out / "CHECKPOINT").write_text(str(ckpt) + "\n", encoding="utf-8")
        print(ckpt)
        return 0
    res = run_demo(preset, out, progress=not args.quiet, shared=args.shared, executor=executor)
    print(res["tables_md"])
    print(f"\nreport: {out / 'report.md'}\nmetrics: {out / 'metrics.json'}", file=sys.stderr)
    return 0


# --------------------------------------------------------------------------------------
# Stage bookkeeping
# --------------------------------------------------------------------------------------


def key_of(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:10]


class Stages:
    """Stage folders with ``DONE.json`` markers; prints progress lines."""

    def __init__(self, root: Path, total: int, progress: bool = True):
        self.root = root
        self.total = total
        self.k = 0
        self.progress = progress
        self.timings: dict[str, float] = {}

    def say(self, msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    def run(self, name: str, folder: Path, fn: Callable[[Path], dict[str, Any]], inputs: Any = None,
            relevant: Callable[[Any], Any] | None = None) -> dict[str, Any]:
        """``relevant``: the part of ``inputs`` the folder depends on (compared on reuse; default all)."""
        self.k += 1
        done = folder / "DONE.json"
        tag = f"[demo {self.k}/{self.total}] {name}"
        if done.exists():
            info = json.loads(done.read_text(encoding="utf-8"))
            want = json.loads(json.dumps(inputs, default=str))
            pick = relevant or (lambda x: x)
            if "inputs" in info and pick(info["inputs"]) != pick(want):
                raise SystemExit(f"{tag}: {folder} was made with other settings ({info['inputs']!r}, now {want!r}); "
                                 f"use another --out or delete {folder}")
            self.say(f"{tag}: done before ({folder}), skipped")
            self.timings[name] = float(info.get("seconds", 0.0))
            return info
        self.say(f"{tag}: running -> {folder}")
        folder.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        info = fn(folder) or {}
        info["seconds"] = round(time.perf_counter() - t0, 2)
        info["inputs"] = inputs
        tmp = folder / ".DONE.json.tmp"
        tmp.write_text(json.dumps(info, indent=1, default=str), encoding="utf-8")
        os.replace(tmp, done)
        self.timings[name] = info["seconds"]
        self.say(f"{tag}: finished in {info['seconds']:.1f} s")
        return info


# --------------------------------------------------------------------------------------
# Episodes
# --------------------------------------------------------------------------------------


def vln_options(p: DemoPreset):
    from .tasks.vln_suite import VLNSuiteOptions

    return VLNSuiteOptions(episodes_per_scene=2, min_rooms=p.min_rooms, max_rooms=p.max_rooms,
                           min_geodesic_m=p.min_geodesic_m, max_geodesic_m=p.max_geodesic_m)


def tiny_vln_episodes(suite: str, split: str, n: int, p: DemoPreset, offset: int = 0) -> list:
    """The preset's VLN suite (``tasks.vln_suite.TINY`` for every preset here): ``EvalEpisode``
    objects with ids ``<suite>-<k+1>``, episodes ``offset .. offset+n-1`` of the split; episode
    ``k`` is the same whatever ``n`` and ``offset`` are."""
    from .tasks.suites import generated_vln_episodes

    return generated_vln_episodes(suite, split, n, vln_options(p), max_steps=p.vln_max_steps, offset=offset,
                                  id_prefix=f"{suite}-")


def record_trajectories(p: DemoPreset, folder: Path, progress: bool) -> dict[str, Any]:
    from .sim.expert import DecoyViews, Perturbation, StopViews, record_expert_trajectory
    from .tasks.suites import make_env

    specs: list[tuple[str, Any]] = []
    for suite, n in p.vln_train.items():
        for ep in tiny_vln_episodes(suite, "train", n, p):
            specs.append((suite, ep.spec))
    if p.quard_train_per_task:
        from .tasks.quard import quard_episode
        from .tasks.quard_rules import QUARD_TASKS

        for task in QUARD_TASKS:
            for i in range(p.quard_train_per_task):
                specs.append(("quard", quard_episode(task, "train", i)))
    env = None
    ok, steps, folders = 0, 0, []
    try:
        for k, (suite, spec) in enumerate(specs, 1):
            d = folder / f"{suite}-{spec.episode_id}".replace("/", "_")
            if not (d / "trajectory.json").exists():
                env = env or make_env("go2", p.image_size, render=True)
                perturb = Perturbation(rate=p.expert_perturb) if p.expert_perturb > 0 and suite != "quard" else None
                views = (StopViews(n=p.expert_stop_views, max_m=p.expert_visible_stop_m or 2.0)
                         if p.expert_stop_views > 0 and suite != "quard" else None)
                decoys = (DecoyViews(n=p.expert_decoy_views, max_m=p.expert_visible_stop_m or 2.0)
                          if p.expert_decoy_views > 0 and suite != "quard" else None)
                record_expert_trajectory(env, spec, d, suite=suite, perturb=perturb, visible_stop_m=p.expert_visible_stop_m,
                                         face_turn_frac=p.expert_face_turn_frac, stop_views=views, decoy_views=decoys)
            from .trajectory import Trajectory

            t = Trajectory.load(d)
            ok += bool(t.success)
            steps += len(t.steps)
            folders.append(str(d))
            if progress and (k % 10 == 0 or k == len(specs)):
                print(f"  expert rollouts {k}/{len(specs)}", file=sys.stderr, flush=True)
    finally:
        if env is not None:
            env.close()
    return {"trajectories": folders, "expert_success": ok, "steps": steps}


# --------------------------------------------------------------------------------------
# Data variants (ablations of the rationale)
# --------------------------------------------------------------------------------------

NO_COT = "I act on the instruction and the current observation."  # constant rationale: no information


def rewrite_rationale(src: Path, dst: Path, keep: tuple[str, ...] | None, modalities: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Copy a dataset, replacing the rationale of records whose granularity is not in ``keep``
    with the constant ``NO_COT`` (answers and action targets untouched: the paper's No-CoT),
    and dropping observation modalities not in ``modalities``."""
    from .schema import format_output, parse_output

    n, replaced = 0, 0
    with open(src, encoding="utf-8") as fi, open(dst, "w", encoding="utf-8") as fo:
        for line in fi:
            if not line.strip():
                continue
            r = json.loads(line)
            n += 1
            if keep is not None and r["granularity"] not in keep:
                _, ans = parse_output(r["output"])
                r["output"] = format_output(NO_COT, ans)
                replaced += 1
            if modalities is not None:
                r["observation"] = {m: v for m, v in r["observation"].items() if m in modalities}
            fo.write(json.dumps(r, separators=(",", ":")) + "\n")
    return {"records": n, "rationale_replaced": replaced}


# --------------------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------------------


@dataclass
class Variant:
    """What an ablation changes. ``cfg`` overrides apply to every training stage."""

    name: str = "default"
    cfg: list[str] = field(default_factory=list)  # dotted MobileVLAConfig overrides
    rationale: tuple[str, ...] | None = None  # granularities whose rationale is kept (None: all)
    modalities: tuple[str, ...] | None = None  # observation modalities kept (None: all)
    objective: str | None = "grpo"  # grpo | ppo | reward_sft | None (SFT only)
    interfaces: tuple[str, ...] | None = None  # evaluated action interfaces (None: the preset's)


def build_config(p: DemoPreset, v: Variant, stage_overrides: list[str] = ()):
    from .config import load_config

    ov = [
        f"seed={p.seed}", f"sim.image_size={p.image_size}", f"model.image_size={p.image_size}",
        f"model.max_new_tokens={p.max_new_tokens}",
        f"sft.batch_size={p.batch_size}", f"sft.lr={p.sft_lr}", f"sft.bf16={str(p.bf16).lower()}",
        "sft.tensorboard=false", "sft.log_every=5", "sft.save_every=0", "sft.keep_last=1",
        f"grpo.steps={p.grpo_steps}", f"grpo.num_generations={p.grpo_generations}", f"grpo.inputs_per_update={p.grpo_inputs}",
        f"grpo.lr={p.grpo_lr}", f"grpo.max_new_tokens={p.max_new_tokens}", f"grpo.bf16={str(p.bf16).lower()}",
        "grpo.tensorboard=false", "grpo.save_every=0", "grpo.keep_last=1", "grpo.epochs_per_batch=2",
        *p.model_overrides, *v.cfg, *stage_overrides,
    ]
    return load_config("tiny", overrides=ov), ov


def _without_display(overrides: list[str]) -> list[str]:
    """The overrides less the progress bars' switches, which change no result: a run with
    ``--quiet`` finds the folders of one without it."""
    return [o for o in overrides if o.split("=", 1)[0] not in ("sft.progress", "grpo.progress")]


def _sft_only(overrides: list[str]) -> list[str]:
    """The overrides that matter to the SFT stages (GRPO settings do not: shared SFT folders)."""
    return [o for o in _without_display(overrides) if not o.startswith("grpo.")]


class Pipeline:
    """The demo's stages for one preset and variant; stage folders are keyed by their inputs,
    so variants that share a prefix (data, SFT stage 1, ...) share its folders."""

    def __init__(self, preset: DemoPreset, out: Path, variant: Variant | None = None, progress: bool = True, shared: Path | None = None,
                 executor: Any = None):
        self.p = preset
        self.executor = executor  # mobilevla.executor.ExecutorConfig for the evaluation and the rollouts (None: local)
        self.v = variant or Variant()
        self.out = Path(out)
        self.shared = Path(shared) if shared else self.out
        self.progress = progress
        self.stages = Stages(self.out, 8, progress)

    # ---------------------------------------------------------------- stages
    def episodes(self) -> dict[str, Any]:
        p = self.p
        inputs = {"vln_train": p.vln_train, "quard": p.quard_train_per_task, "rooms": [p.min_rooms, p.max_rooms],
                  "geo": [p.min_geodesic_m, p.max_geodesic_m], "steps": p.vln_max_steps, "img": p.image_size}
        if p.expert_perturb > 0:
            inputs["perturb"] = p.expert_perturb
        if p.expert_visible_stop_m is not None:
            inputs["visible_stop_m"] = p.expert_visible_stop_m
        if p.expert_face_turn_frac != 1.0:
            inputs["face_turn_frac"] = p.expert_face_turn_frac
        if p.expert_stop_views > 0:
            inputs["stop_views"] = p.expert_stop_views
        if p.expert_decoy_views > 0:
            inputs["decoy_views"] = p.expert_decoy_views
        folder = self.shared / "trajectories"
        return self.stages.run("episodes (expert rollouts, train split)", folder, lambda d: record_trajectories(p, d, self.progress), inputs)

    def data(self, traj: dict[str, Any]) -> Path:
        from .data.config import DataConfig

        p = self.p
        base = self.shared / ("data" if p.step_facts == "observable" else f"data-{p.step_facts}")

        def gen(d: Path) -> dict[str, Any]:
            from .data.engine import generate, load_sources

            dcfg = DataConfig(mix=dict(p.mix), seed=p.seed, step_facts=p.step_facts)
            res = generate(load_sources(traj["trajectories"]), d, dcfg, progress=self.progress)
            return {"dataset": str(res.dataset), "stats": res.stats.get("final", {})}

        from .data.template_teacher import TEMPLATE_VERSION

        # the teacher's version too: a folder written by an older template is refused, not reused
        info = self.stages.run("data engine (template teacher + 4-stage QC)", base, gen,
                               {"mix": p.mix, "step_facts": p.step_facts, "teacher": TEMPLATE_VERSION})
        ds = Path(info["dataset"])
        if self.v.rationale is None and self.v.modalities is None:
            return ds
        vk = key_of([self.v.rationale, self.v.modalities])
        vdir = base / f"variant-{vk}"
        vdir.mkdir(parents=True, exist_ok=True)
        dst = vdir / ds.name
        if not dst.exists():
            # observation paths are relative to the JSONL folder: link the obs folder
            obs = vdir / "obs"
            if not obs.exists():
                os.symlink(os.path.relpath(ds.parent / "obs", vdir), obs)
            tmp = vdir / (ds.name + ".tmp")
            rewrite_rationale(ds, tmp, self.v.rationale, self.v.modalities)
            os.replace(tmp, dst)
        return dst

    def vision(self, traj: dict[str, Any]) -> Path | None:
        """Vision pretraining of the tiny encoders on the trajectories' labels (None: off)."""
        p = self.p
        if p.vision_pretrain_steps <= 0:
            self.stages.k += 1
            self.stages.say(f"[demo {self.stages.k}/{self.stages.total}] vision pretraining: off in this preset")
            return None
        from .train.vision_pretrain import VisionPretrainConfig, pretrain_vision

        cfg, _ = build_config(p, self.v)
        vcfg = VisionPretrainConfig(steps=p.vision_pretrain_steps, batch_size=p.vision_pretrain_batch, seed=p.seed,
                                    progress=self.progress)
        inputs = {"trajectories": len(traj["trajectories"]), "image_size": cfg.model.image_size,
                  "config": {k: v for k, v in asdict(vcfg).items() if k != "progress"}}
        folder = self.shared / f"vision-{key_of([traj['trajectories'], inputs])}"

        def fn(d: Path) -> dict[str, Any]:
            info = pretrain_vision(cfg, traj["trajectories"], d, vcfg)
            return {"val_metrics": info["val_metrics"], "frames": info["frames"]}

        self.stages.run("vision pretraining (tiny encoders, simulator labels)", folder, fn, inputs)
        return folder

    def sft(self, dataset: Path, encoder_init: Path | None = None) -> Path:
        from .train.sft import train_sft

        p = self.p
        enc = [f"sft.encoder_init={encoder_init}"] if encoder_init is not None else []
        cfg1, ov1 = build_config(p, self.v, [f"sft.max_steps={p.sft_long_steps}", f"sft.progress={str(self.progress).lower()}", *enc])
        k1 = key_of([str(dataset), _sft_only(ov1)])
        d1 = self.shared / f"sft-long-{k1}"

        def s1(d: Path) -> dict[str, Any]:
            r = train_sft(cfg1, [dataset], d, stage="long", resume="auto")
            return {"final": str(r.final), "steps": r.steps, "last": r.history[-1] if r.history else {}}

        self.stages.run("SFT stage 1 (episode + nav, L_CoT)", d1, s1, ov1, relevant=_sft_only)
        cfg2, ov2 = build_config(p, self.v, [f"sft.max_steps={p.sft_action_steps}", f"sft.progress={str(self.progress).lower()}"])
        k2 = key_of([k1, _sft_only(ov2)])
        d2 = self.shared / f"sft-action-{k2}"

        def s2(d: Path) -> dict[str, Any]:
            r = train_sft(cfg2, [dataset], d, stage="action", init=d1 / "final", resume="auto")
            return {"final": str(r.final), "steps": r.steps, "last": r.history[-1] if r.history else {}}

        self.stages.run("SFT stage 2 (step + action decoder)", d2, s2, ov2, relevant=_sft_only)
        self._sft_key = k2
        return d2 / "final"

    def dagger(self, dataset: Path, init: Path) -> Path:
        """``dagger_rounds`` rounds of policy rollouts + expert labels + SFT stage 2 on the
        aggregated data (the stage-2 data and every round's rollouts); returns the checkpoint."""
        p = self.p
        if p.dagger_rounds <= 0:
            return init
        from .data.config import DataConfig
        from .train.sft import train_sft

        ckpt, extra = init, []
        for r in range(1, p.dagger_rounds + 1):
            beta = p.dagger_beta ** r
            key = key_of([self._sft_key, r, p.dagger_episodes, p.dagger_beta, p.dagger_steps])
            rdir = self.shared / f"dagger-{key}"

            def roll(d: Path, ckpt=ckpt, beta=beta) -> dict[str, Any]:
                from .data.engine import generate, load_sources
                from .eval.rollouts import record_policy_rollouts

                eps = tiny_vln_episodes("r2r", "train", p.dagger_episodes, p)
                folders = record_policy_rollouts(ckpt, eps, d / "trajectories", beta=beta, seed=p.seed, batch=p.eval_batch,
                                                 image_size=p.image_size, visible_stop_m=p.expert_visible_stop_m,
                                                 face_turn_frac=p.expert_face_turn_frac, max_steps=p.model_max_steps,
                                                 progress=self.progress, executor=self.executor, workers=p.workers)
                res = generate(load_sources(folders), d / "data", DataConfig(mix={"step": 1.0}, seed=p.seed + r, step_facts=p.step_facts),
                               progress=self.progress)
                from .trajectory import Trajectory

                ok = sum(bool(Trajectory.load(f).success) for f in folders)
                return {"dataset": str(res.dataset), "rollouts": len(folders), "rollout_success": ok, "stats": res.stats.get("final", {})}

            self.stages.total += 2
            info = self.stages.run(f"DAgger round {r}: policy rollouts (beta {beta:g}) + expert labels", rdir / "rollouts", roll,
                                   {"checkpoint": str(ckpt), "beta": beta, "episodes": p.dagger_episodes})
            extra.append(Path(info["dataset"]))
            cfg, ov = build_config(p, self.v, [f"sft.max_steps={p.dagger_steps}", f"sft.progress={str(self.progress).lower()}"])

            def retrain(d: Path, cfg=cfg, ckpt=ckpt, data=[dataset, *extra]) -> dict[str, Any]:
                res = train_sft(cfg, data, d, stage="action", init=ckpt, resume="auto")
                return {"final": str(res.final), "steps": res.steps, "last": res.history[-1] if res.history else {}}

            self.stages.run(f"DAgger round {r}: SFT stage 2 on the aggregated data", rdir / "sft-action", retrain,
                            [str(ckpt), _sft_only(ov), [str(x) for x in extra]], relevant=lambda x: [x[0], x[2]])
            ckpt = rdir / "sft-action" / "final"
            self._sft_key = key_of([self._sft_key, "dagger", r])
        return ckpt

    def rl(self, dataset: Path, init: Path) -> Path:
        if self.v.objective is None:
            self.stages.k += 1
            self.stages.say(f"[demo {self.stages.k}/{self.stages.total}] GRPO: not part of this variant (SFT only)")
            return init
        from .train.grpo import train_grpo

        p = self.p
        cfg, ov = build_config(p, self.v, [f"grpo.objective={self.v.objective}", f"grpo.progress={str(self.progress).lower()}"])
        k = key_of([self._sft_key, _without_display(ov)])
        d = self.shared / f"{self.v.objective}-{k}"

        def g(dd: Path) -> dict[str, Any]:
            r = train_grpo(cfg, [dataset], dd, init=init, resume="auto")
            keep = ("reward", "reward_mov", "reward_beh", "reward_fmt", "kl", "adv_contrib_mov", "adv_contrib_beh", "adv_contrib_fmt")
            mean = {kk: sum(h[kk] for h in r.history if kk in h) / max(1, sum(1 for h in r.history if kk in h)) for kk in keep}
            return {"final": str(r.final), "steps": r.steps, "mean": mean, "first": r.history[0] if r.history else {},
                    "last": r.history[-1] if r.history else {}}

        self.rl_info = self.stages.run(f"{self.v.objective.upper()} (offline, decoder frozen)", d, g, ov, relevant=_without_display)
        return d / "final"

    def evaluate(self, ckpt: Path, baselines: bool = True) -> dict[str, Any]:
        """All evaluation runs; returns ``{"runs": {run_name: metrics}}``."""
        p = self.p
        ev = self.out / "eval"
        interfaces = self.v.interfaces or p.interfaces
        plan: list[tuple[str, str, Any, Callable[[Path], dict[str, Any]]]] = []

        def add_model(tag: str, suite: str, eps: list, fold: int, iface: str, max_steps: int | None):
            def fn(d: Path, eps=eps, iface=iface, fold=fold) -> dict[str, Any]:
                from .eval.model_policy import run_checkpoint

                m = run_checkpoint(ckpt, suite=suite, split=p.eval_split, out=d, episodes=eps, action_interface=iface,
                                   workers=p.workers, seed=fold, max_steps=max_steps, image_size=p.image_size,
                                   save_frames=fold == 0, progress=self.progress, modalities=self.v.modalities,
                                   batch=p.eval_batch, executor=self.executor)
                return {"metrics": m}
            plan.append((f"model-{iface}", suite, fold, fn))

        def add_base(policy: str, tag: str, eps: list, fold: int):
            def fn(d: Path, eps=eps, policy=policy, fold=fold) -> dict[str, Any]:
                from .eval.runner import RunConfig, run_suite

                cfg = RunConfig(policy=policy, suite=eps[0].suite, split=p.eval_split, out=str(d), workers=1, seed=fold,
                                image_size=p.image_size)
                return {"metrics": run_suite(cfg, episodes=eps, executor=self.executor)}
            plan.append((policy, tag, fold, fn))

        for fold in range(p.folds):
            eps = tiny_vln_episodes("r2r", p.eval_split, p.eval_episodes, p, offset=fold * p.eval_episodes)
            for iface in interfaces:
                if iface == "decoder" or fold < p.parsing_folds:
                    add_model(iface, "r2r", eps, fold, iface, p.model_max_steps)
            if baselines:
                for b in ("random", "forward", "oracle"):
                    add_base(b, "r2r", eps, fold)
        if p.rxr_episodes:
            eps = tiny_vln_episodes("rxr", p.eval_split, p.rxr_episodes, p)
            for iface in interfaces:
                add_model(iface, "rxr", eps, 0, iface, p.model_max_steps)
            if baselines:
                for b in ("random", "forward", "oracle"):
                    add_base(b, "rxr", eps, 0)
        if p.quard_per_task:
            from .tasks.suites import build_episodes

            eps = build_episodes("quard", p.eval_split, p.quard_per_task)
            if p.quard_model:
                add_model("decoder", "quard", eps, 0, "decoder", p.model_max_steps)
            if baselines:
                for b in ("random", "forward", "oracle"):
                    add_base(b, "quard", eps, 0)
        if p.g1_per_task:
            from .tasks.suites import build_episodes

            eps = build_episodes("g1", p.eval_split, p.g1_per_task)
            if p.g1_model:
                add_model("decoder", "g1", eps, 0, "decoder", p.model_max_steps)
            if baselines:
                for b in ("random", "forward", "oracle"):
                    add_base(b, "g1", eps, 0)

        self.stages.k += 1
        self.stages.say(f"[demo {self.stages.k}/{self.stages.total}] closed-loop evaluation: {len(plan)} runs -> {ev}")
        runs: dict[str, Any] = {}
        t0 = time.perf_counter()
        for i, (policy, suite, fold, fn) in enumerate(plan, 1):
            name = f"{policy}-{suite}-f{fold}"
            d = ev / name
            done = d / "DONE.json"
            if done.exists():
                runs[name] = json.loads(done.read_text(encoding="utf-8"))["metrics"]
                continue
            t = time.perf_counter()
            m = fn(d)["metrics"]
            runs[name] = m
            done.write_text(json.dumps({"metrics": m}, default=str), encoding="utf-8")
            self.stages.say(f"  eval {i}/{len(plan)} {name}: SR={m.get('SR', m.get('average', float('nan')))} "
                            f"({time.perf_counter() - t:.1f} s)")
        self.stages.timings["eval"] = round(time.perf_counter() - t0, 2)
        return {"runs": runs}

    # ---------------------------------------------------------------- all
    def train(self) -> tuple[Path, Path]:
        traj = self.episodes()
        self.traj_info = traj
        ds = self.data(traj)
        enc = self.vision(traj)
        ck = self.sft(ds, enc)
        ck = self.dagger(ds, ck)
        ck = self.rl(ds, ck)
        return ds, ck


def run_demo(preset: DemoPreset, out: Path, progress: bool = True, shared: Path | None = None, executor: Any = None) -> dict[str, Any]:
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    (out / "demo_config.json").write_text(json.dumps({"preset": asdict(preset)}, indent=1), encoding="utf-8")
    pipe = Pipeline(preset, out, progress=progress, shared=shared, executor=executor)
    ds, ckpt = pipe.train()
    from .configuration import save_config

    cfg, _ = build_config(preset, pipe.v)
    save_config(cfg, out / "config.yaml")
    ev = pipe.evaluate(ckpt)
    pipe.stages.k += 1
    pipe.stages.say(f"[demo {pipe.stages.k}/{pipe.stages.total}] report")
    from .eval.report import build_demo_report

    data_stats = json.loads((ds.parent / "stats.json").read_text(encoding="utf-8")) if (ds.parent / "stats.json").exists() else {}
    res = build_demo_report(
        out, ev["runs"], preset=asdict(preset), checkpoint=str(ckpt), data_stats=data_stats,
        training=_training_summary(pipe.shared), timings={**pipe.stages.timings, "total": round(time.perf_counter() - t0, 2)},
        html_pages=preset.html_pages,
    )
    return res


def _training_summary(out: Path) -> dict[str, Any]:
    s: dict[str, Any] = {}
    for d in sorted(out.iterdir()):
        done = d / "DONE.json"
        if d.is_dir() and done.exists() and d.name.split("-")[0] in ("sft", "grpo", "ppo", "reward_sft"):
            info = json.loads(done.read_text(encoding="utf-8"))
            s[d.name] = {k: info.get(k) for k in ("steps", "seconds", "last", "mean") if k in info}
    return s


__all__ = ["add_parser", "run_demo", "PRESETS", "DemoPreset", "Pipeline", "Variant", "tiny_vln_episodes", "rewrite_rationale"]
