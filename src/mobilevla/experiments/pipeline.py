"""The pipeline of one experiment and variant, stage by stage, resumable.

Stages (each leaves ``<stage dir>/DONE.json`` and is skipped when run again; the training
stages also resume from their own checkpoints)::

    1 episodes   tiny R2R-style episodes (2-3 rooms, goals 5-9 m away; RxR-style with
                 ``vln_train["rxr"]``, QUARD with ``quard_train_per_task``, G1 with
                 ``g1_train_per_task``), train split; the simulator's expert demonstrates them
                 (``data.simsource.record_episode``)
    2 data       the CoT data engine (template teacher -> 4-stage QC) -> MobileVLA-CoT JSONL
    3 vision     vision pretraining of the tiny RGB / depth encoders on the expert's object
                 labels (train.vision_pretrain; ``vision_pretrain_steps=0`` skips it)
    4 sft-long   SFT stage 1 (episode + nav records, L_CoT)
    5 sft-action SFT stage 2 (step records, L_CoT + L_loc + L_beh, the action decoder)
      dagger     ``dagger_rounds`` rounds of policy rollouts labelled by the expert + SFT stage 2
    6 grpo       offline GRPO from the stage-2 checkpoint (decoder frozen)
    7 eval       closed-loop evaluation: the trained policy (learned decoder and deterministic
                 parsing) beside the random, forward-only and oracle baselines, over ``folds``
                 disjoint episode sets (seeds 0..folds-1)
    8 report     report.md, metrics.json, BEV maps, per-episode HTML pages

Stage folders are keyed by their inputs (``stages.key_of``), so variants that share a prefix
(the trajectories, the dataset, SFT stage 1, ...) share its folders. Only the standard library
is imported at module level (torch, mujoco and the rest load inside the stages).
"""

from __future__ import annotations

import functools
import json
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any, Callable

from .episodes import instruction_parts, record_trajectories, tiny_vln_episodes
from .presets import ExperimentConfig
from .stages import Stages, key_of
from .variants import Variant, build_config, rewrite_rationale, sft_only, without_display

# The data engine's QC of G1 step records: 2 checks them against the simulator G1's full lateral
# range (data.QCConfig.g1_limits); a dataset with G1 trials is kept in its own folder per version,
# so one made under the narrower range is never reused as if it were current.
G1_QC_VERSION = 2


class Pipeline:
    """The stages of one experiment and variant; stage folders are keyed by their inputs, so
    variants that share a prefix (data, SFT stage 1, ...) share its folders. ``shared``: where
    the stage folders go (default ``out``); the evaluation runs always go to ``out/eval``."""

    def __init__(self, preset: ExperimentConfig, out: Path, variant: Variant | None = None, progress: bool = True, shared: Path | None = None,
                 executor: Any = None):
        self.p = preset
        self.executor = executor  # mobilevla.executor.ExecutorConfig for the evaluation and the rollouts (None: local)
        self.v = variant or Variant()
        if self.v.rationale is None and preset.cot_granularities is not None:
            self.v = replace(self.v, rationale=tuple(preset.cot_granularities))
        self.out = Path(out)
        self.shared = Path(shared) if shared else self.out
        self.progress = progress
        self.stages = Stages(self.out, 8, progress)

    # ---------------------------------------------------------------- stages
    def episodes(self) -> dict[str, Any]:
        p = self.p
        inputs = {"vln_train": p.vln_train, "quard": p.quard_train_per_task, "rooms": [p.min_rooms, p.max_rooms],
                  "geo": [p.min_geodesic_m, p.max_geodesic_m], "steps": p.vln_max_steps, "img": p.image_size}
        if p.g1_train_per_task:
            inputs["g1"] = p.g1_train_per_task
        if p.expert_perturb > 0:
            inputs["perturb"] = p.expert_perturb
        if p.expert_g1_reach_perturb > 0 and p.g1_train_per_task:
            inputs["g1_reach_perturb"] = p.expert_g1_reach_perturb
        if p.expert_visible_stop_m is not None:
            inputs["visible_stop_m"] = p.expert_visible_stop_m
        if p.expert_face_turn_frac != 1.0:
            inputs["face_turn_frac"] = p.expert_face_turn_frac
        if p.expert_stop_views > 0:
            inputs["stop_views"] = p.expert_stop_views
        if p.expert_decoy_views > 0:
            inputs["decoy_views"] = p.expert_decoy_views
        folder = self.shared / "trajectories"

        def record(d: Path) -> dict[str, Any]:
            return record_trajectories(p, self._trajectory_store(inputs) or d, self.progress, executor=self.executor)

        return self.stages.run("episodes (expert rollouts, train split)", folder, record, inputs)

    def _trajectory_store(self, inputs: dict[str, Any]) -> Path | None:
        """The shared recordings folder of this expert setting (``trajectory_store``), with its
        ``SETTINGS.json``: keyed by everything a recording depends on, not by how many episodes a
        run asks for (training episode k of a suite is the same whatever the count); None
        without a store."""
        if not self.p.trajectory_store:
            return None
        setting = {k: v for k, v in inputs.items() if k != "vln_train"}
        store = Path(self.p.trajectory_store) / f"expert-{key_of(setting)}"
        store.mkdir(parents=True, exist_ok=True)
        (store / "SETTINGS.json").write_text(json.dumps(setting, indent=1, sort_keys=True), encoding="utf-8")
        return store

    def _data_config(self, mix: dict[str, float], seed: int):
        """The data engine's config of this experiment (its rationale facts and teacher layout)."""
        from ..data.config import DataConfig, TeacherConfig

        parts = {}
        if self.p.instruction_part:
            parts = instruction_parts(self.p)
        return DataConfig(mix=mix, seed=seed, step_facts=self.p.step_facts,
                          teacher=TeacherConfig(goal_check=self.p.goal_check, goal_claim_range_m=self.p.goal_claim_range_m,
                                                instruction_part=self.p.instruction_part),
                          object_list=self.p.perception == "object_list", frame_stride=self.frame_stride, instruction_parts=parts,
                          task_parts=self.task_parts, history_parts=self.history_parts, g1_phase_goals=self.g1_phase_goals)

    @property
    def task_parts(self) -> bool:
        """Whether episodes without route sentences (QUARD, G1) carry their task's sentence
        (DataConfig.task_parts): with the instruction part on and such episodes in training."""
        return self.p.instruction_part and (self.p.quard_train_per_task > 0 or self.p.g1_train_per_task > 0)

    @property
    def g1_phase_goals(self) -> bool:
        """Whether G1 rationales name their phase's furniture as the goal (DataConfig.g1_phase_goals):
        with it on and G1 trials in training."""
        return self.p.g1_phase_goals and self.p.g1_train_per_task > 0

    @functools.cached_property
    def _model_config(self):
        """The policy's model config, which its step records must match."""
        cfg, _ = build_config(self.p, self.v)
        return cfg.model

    @property
    def frame_stride(self) -> int:
        """The policy's RGB frame stride (model.rgb_frame_stride), which its step records must share."""
        return int(self._model_config.rgb_frame_stride)

    @property
    def history_parts(self) -> bool:
        """Whether the records' history entries carry their sentences (DataConfig.history_parts):
        model.history_format=nav_step_part shows them, with the instruction part on."""
        return self._model_config.history_format == "nav_step_part" and self.p.instruction_part

    def data(self, traj: dict[str, Any]) -> Path:

        from ..data.template_teacher import TEMPLATE_VERSION, TemplateTeacher

        p = self.p
        teacher = TemplateTeacher(goal_check=p.goal_check, goal_claim_range_m=p.goal_claim_range_m, instruction_part=p.instruction_part)
        # the folder is named by the teacher's layout and claim range, as its version is
        # ("template-v3-goal-check" -> data-goal-check/, "template-v3-claim3m" -> data-claim3m/)
        base = self.shared / ("data" + ("" if p.step_facts == "observable" else f"-{p.step_facts}")
                              + teacher.version.removeprefix(TEMPLATE_VERSION) + ("-objects" if p.perception == "object_list" else "")
                              + (f"-stride{stride}" if (stride := self.frame_stride) != 1 else "")
                              + ("-history-parts" if self.history_parts else "") + ("-task-parts" if self.task_parts else "")
                              + ("-g1-goals" if self.g1_phase_goals else "")
                              + (f"-qc{G1_QC_VERSION}" if p.g1_train_per_task > 0 else ""))

        def gen(d: Path) -> dict[str, Any]:
            from ..data.engine import generate, load_sources

            dcfg = self._data_config(mix=dict(p.mix), seed=p.seed)
            res = generate(load_sources(traj["trajectories"]), d, dcfg, progress=self.progress)
            return {"dataset": str(res.dataset), "stats": res.stats.get("final", {})}

        # the teacher's version too: a folder written by an older template is refused, not reused
        inputs = {"mix": p.mix, "step_facts": p.step_facts, "teacher": teacher.version}
        if p.perception == "object_list":
            inputs["object_list"] = True
        if stride != 1:
            inputs["frame_stride"] = stride
        if self.history_parts:
            inputs["history_parts"] = True
        if self.task_parts:
            inputs["task_parts"] = True
        if p.g1_train_per_task > 0:
            inputs["g1_qc"] = G1_QC_VERSION
        if self.g1_phase_goals:
            inputs["g1_phase_goals"] = True
        info = self.stages.run("data engine (template teacher + 4-stage QC)", base, gen, inputs)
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
            self.stages.announce("vision pretraining: off in this experiment")
            return None
        from ..train.vision_pretrain import VisionPretrainConfig, pretrain_vision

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
        from ..train.sft import train_sft

        p = self.p
        enc = [f"sft.encoder_init={encoder_init}"] if encoder_init is not None else []
        cfg1, ov1 = build_config(p, self.v, [f"sft.max_steps={p.sft_long_steps}", f"sft.progress={str(self.progress).lower()}", *enc])
        k1 = key_of([str(dataset), sft_only(ov1)])
        d1 = self.shared / f"sft-long-{k1}"

        def s1(d: Path) -> dict[str, Any]:
            r = train_sft(cfg1, [dataset], d, stage="long", resume="auto")
            return {"final": str(r.final), "steps": r.steps, "last": r.history[-1] if r.history else {}}

        self.stages.run("SFT stage 1 (episode + nav, L_CoT)", d1, s1, ov1, relevant=sft_only)
        cfg2, ov2 = build_config(p, self.v, [f"sft.max_steps={p.sft_action_steps}", f"sft.progress={str(self.progress).lower()}"])
        k2 = key_of([k1, sft_only(ov2)])
        d2 = self.shared / f"sft-action-{k2}"

        def s2(d: Path) -> dict[str, Any]:
            r = train_sft(cfg2, [dataset], d, stage="action", init=d1 / "final", resume="auto")
            return {"final": str(r.final), "steps": r.steps, "last": r.history[-1] if r.history else {}}

        self.stages.run("SFT stage 2 (step + action decoder)", d2, s2, ov2, relevant=sft_only)
        self._sft_key = k2
        return d2 / "final"

    def dagger(self, dataset: Path, init: Path) -> Path:
        """``dagger_rounds`` rounds of policy rollouts + expert labels + SFT stage 2 on the
        aggregated data (the stage-2 data and every round's rollouts); returns the checkpoint."""
        p = self.p
        if p.dagger_rounds <= 0:
            return init
        from ..train.sft import train_sft

        ckpt, extra = init, []
        for r in range(1, p.dagger_rounds + 1):
            beta = p.dagger_beta ** r
            key, next_sft_key = dagger_round_keys(self._sft_key, r, p)
            rdir = self.shared / f"dagger-{key}"

            def roll(d: Path, ckpt=ckpt, beta=beta) -> dict[str, Any]:
                from ..data.engine import generate, load_sources
                from ..eval.rollouts import record_policy_rollouts

                eps = dagger_episodes(p)
                folders = record_policy_rollouts(ckpt, eps, d / "trajectories", beta=beta, seed=p.seed, batch=p.eval_batch,
                                                 image_size=p.image_size, visible_stop_m=p.expert_visible_stop_m,
                                                 face_turn_frac=p.expert_face_turn_frac, max_steps=p.model_max_steps,
                                                 progress=self.progress, executor=self.executor, workers=p.stage_workers("model"))
                res = generate(load_sources(folders), d / "data", self._data_config(mix={"step": 1.0}, seed=p.seed + r),
                               progress=self.progress)
                from ..trajectory import Trajectory

                ok = sum(bool(Trajectory.load(f).success) for f in folders)
                return {"dataset": str(res.dataset), "rollouts": len(folders), "rollout_success": ok, "stats": res.stats.get("final", {})}

            self.stages.total += 2
            what = {"checkpoint": str(ckpt), "beta": beta, "episodes": p.dagger_episodes}
            if p.dagger_g1_per_task:
                what["g1_per_task"] = p.dagger_g1_per_task
            info = self.stages.run(f"DAgger round {r}: policy rollouts (beta {beta:g}) + expert labels", rdir / "rollouts", roll, what)
            extra.append(Path(info["dataset"]))
            cfg, ov = build_config(p, self.v, [f"sft.max_steps={p.dagger_steps}", f"sft.progress={str(self.progress).lower()}"])

            def retrain(d: Path, cfg=cfg, ckpt=ckpt, data=[dataset, *extra]) -> dict[str, Any]:
                res = train_sft(cfg, data, d, stage="action", init=ckpt, resume="auto")
                return {"final": str(res.final), "steps": res.steps, "last": res.history[-1] if res.history else {}}

            self.stages.run(f"DAgger round {r}: SFT stage 2 on the aggregated data", rdir / "sft-action", retrain,
                            [str(ckpt), sft_only(ov), [str(x) for x in extra]], relevant=lambda x: [x[0], x[2]])
            ckpt = rdir / "sft-action" / "final"
            self._sft_key = next_sft_key
        return ckpt

    def rl(self, dataset: Path, init: Path) -> Path:
        if self.v.objective is None:
            self.stages.announce("GRPO: not part of this variant (SFT only)")
            return init
        from ..train.grpo import train_grpo

        p = self.p
        cfg, ov = build_config(p, self.v, [f"grpo.objective={self.v.objective}", f"grpo.progress={str(self.progress).lower()}"])
        k = key_of([self._sft_key, without_display(ov)])
        d = self.shared / f"{self.v.objective}-{k}"

        def g(dd: Path) -> dict[str, Any]:
            r = train_grpo(cfg, [dataset], dd, init=init, resume="auto")
            keep = ("reward", "reward_mov", "reward_beh", "reward_fmt", "kl", "adv_contrib_mov", "adv_contrib_beh", "adv_contrib_fmt")
            mean = {kk: sum(h[kk] for h in r.history if kk in h) / max(1, sum(1 for h in r.history if kk in h)) for kk in keep}
            return {"final": str(r.final), "steps": r.steps, "mean": mean, "first": r.history[0] if r.history else {},
                    "last": r.history[-1] if r.history else {}}

        self.rl_info = self.stages.run(f"{self.v.objective.upper()} (offline, decoder frozen)", d, g, ov, relevant=without_display)
        return d / "final"

    def evaluate(self, ckpt: Path, baselines: bool = True) -> dict[str, Any]:
        """All evaluation runs; returns ``{"runs": {run_name: metrics}}``."""
        p = self.p
        ev = self.out / "eval"
        interfaces = self.v.interfaces or p.interfaces
        plan: list[tuple[str, str, Any, Callable[[Path], dict[str, Any]]]] = []

        def add_model(tag: str, suite: str, eps: list, fold: int, iface: str, max_steps: int | None):
            def fn(d: Path, eps=eps, iface=iface, fold=fold) -> dict[str, Any]:
                from ..eval.model_policy import run_checkpoint

                m = run_checkpoint(ckpt, suite=suite, split=p.eval_split, out=d, episodes=eps, action_interface=iface,
                                   workers=p.stage_workers("model"), seed=fold, max_steps=max_steps, image_size=p.image_size,
                                   save_frames=fold == 0, progress=self.progress, modalities=self.v.modalities,
                                   batch=p.eval_batch, executor=self.executor)
                return {"metrics": m}
            plan.append((f"model-{iface}", suite, fold, fn))

        def add_base(policy: str, tag: str, eps: list, fold: int):
            def fn(d: Path, eps=eps, policy=policy, fold=fold) -> dict[str, Any]:
                from ..eval.runner import RunConfig, run_suite

                # a few episodes play faster here than a process starts (QUARD, G1 baselines)
                workers = p.stage_workers("sim") if len(eps) >= 16 else 1
                cfg = RunConfig(policy=policy, suite=eps[0].suite, split=p.eval_split, out=str(d), workers=workers, seed=fold,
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
        for suite, per_task, with_model in (("quard", p.quard_per_task, p.quard_model), ("g1", p.g1_per_task, p.g1_model)):
            if not per_task:
                continue
            from ..tasks.suites import build_episodes

            eps = build_episodes(suite, p.eval_split, per_task)
            if with_model:
                add_model("decoder", suite, eps, 0, "decoder", p.model_max_steps)
            if baselines:
                for b in ("random", "forward", "oracle"):
                    add_base(b, suite, eps, 0)

        self.stages.announce(f"closed-loop evaluation: {len(plan)} runs -> {ev}")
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


def dagger_round_keys(sft_key: str, r: int, p: ExperimentConfig) -> tuple[str, str]:
    """(the folder key of DAgger round ``r``, the key of the SFT checkpoint it ends with) after the
    SFT checkpoint keyed ``sft_key``. Both depend on every DAgger field, so the later stages (the
    next round, GRPO) of runs that differ only there never share a folder."""
    fields = [sft_key, r, p.dagger_episodes, p.dagger_beta, p.dagger_steps]
    if p.dagger_g1_per_task:  # keys of runs without G1 rollouts stay as they were
        fields.append({"g1_per_task": p.dagger_g1_per_task})
    key = key_of(fields)
    return key, key_of([key, "dagger", r])


def dagger_episodes(p: ExperimentConfig) -> list:
    """The training episodes DAgger rolls the policy out on: the first ``dagger_episodes``
    R2R-style ones, then the first ``dagger_g1_per_task`` trials of each G1 scenario and task."""
    eps = tiny_vln_episodes("r2r", "train", p.dagger_episodes, p) if p.dagger_episodes else []
    if p.dagger_g1_per_task:
        from ..tasks.suites import build_episodes

        eps += build_episodes("g1", "train", p.dagger_g1_per_task)
    return eps


def write_experiment_config(p: ExperimentConfig, out: Path) -> Path:
    """``out/demo_config.json``: the resolved experiment, ``{"preset": {field: value}}``."""
    f = Path(out) / "demo_config.json"
    f.write_text(json.dumps({"preset": asdict(p)}, indent=1), encoding="utf-8")
    return f


def run_demo(preset: ExperimentConfig, out: Path, progress: bool = True, shared: Path | None = None, executor: Any = None) -> dict[str, Any]:
    """Train, evaluate and report one experiment into ``out``; returns ``build_demo_report``'s result."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    write_experiment_config(preset, out)
    pipe = Pipeline(preset, out, progress=progress, shared=shared, executor=executor)
    ds, ckpt = pipe.train()
    from ..configuration import save_config

    cfg, _ = build_config(preset, pipe.v)
    save_config(cfg, out / "config.yaml")
    ev = pipe.evaluate(ckpt)
    pipe.stages.announce("report")
    from ..eval.report import build_demo_report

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


__all__ = ["Pipeline", "run_demo", "write_experiment_config"]
