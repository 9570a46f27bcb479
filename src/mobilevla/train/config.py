"""Training configuration (owned by ``mobilevla.train``): both SFT stages, offline and closed-loop GRPO.

Defaults are the paper's (Implementation details, SFT and GRPO sections); fields the paper
does not fix say so and keep common values.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SFTConfig:
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_ratio: float = 0.03
    scheduler: str = "cosine"  # cosine | linear | constant
    epochs: int = 3
    max_steps: int = 0  # optimizer steps; 0 = run the epochs
    batch_size: int = 8  # per process, per micro-batch
    grad_accum: int = 1
    lambda_omega: float = 0.5  # L_loc = |v - v*|_1 + lambda_omega * |w - w*|
    lambda_loc: float = 1.0
    lambda_beh: float = 1.0
    # none: the paper's plain CE for L_beh; balanced: inverse class-frequency weights (ours, not
    # the paper's; at tiny scale the rare `stop` steps otherwise never win the softmax)
    behavior_weighting: str = "none"
    # Step records whose action is `stop` appear this many times per epoch (ours, not the paper's:
    # one stop per trajectory is ~3% of the step records; 1 = the plain data).
    stop_repeat: int = 1
    # Step records at a phase change other than a stop (train.data.phase_change_records: the
    # behavior differs from the trajectory's step before, e.g. the start of unload or crawl, reach
    # after walking, grasp after reach) appear this many times per epoch (ours: one such step per
    # phase of a trajectory; 1 = the plain data)
    phase_repeat: int = 1
    # The weight of the goal claim's deciding token (" in" / " not" after "The goal is", the token
    # the stop follows; data.template_teacher) in L_CoT, the other tokens weighing 1 (ours, not the
    # paper's: it is one of ~80 rationale tokens; 1 = the plain mean)
    goal_claim_weight: float = 1.0
    # A folder written by vision pretraining (mobilevla train vision): its tiny_cnn encoder
    # weights initialise a freshly built policy ("" = random encoders, as before)
    encoder_init: str = ""
    bf16: bool = False  # bf16 autocast (CPU with AVX-512 BF16/AMX, or GPU)
    max_grad_norm: float = 1.0  # 0 = no clipping
    log_every: int = 10  # optimizer steps
    save_every: int = 0  # optimizer steps; 0 = end of each epoch
    keep_last: int = 2  # periodic checkpoints kept (0 = all)
    shuffle: bool = True
    tensorboard: bool = True
    progress: bool = True


@dataclass
class ClosedLoopConfig:
    """Closed-loop GRPO (``grpo.mode=closed_loop``; ours, beyond the paper): each group is N
    rollouts in the simulator from one training episode's start. The rollout's reward is
    lambda_success * S + lambda_progress * P + lambda_spl * SPL - lambda_collision * C plus the
    paper's step rewards averaged over its decisions (weights ``grpo.lambda_mov/beh/fmt``)."""

    suite: str = "r2r"  # r2r | rxr: generated VLN episodes of the train split
    shape: str = "tiny"  # the generated suite's shape (tasks.vln_suite.SHAPES)
    episodes: int = 200  # the pool of start states (train episodes 0 .. episodes-1)
    max_steps: int = 0  # decisions per rollout; 0 = the episode's budget
    history_steps: int = 4  # state-action pairs in the prompt, as the evaluation's checkpoint policy
    lambda_success: float = 1.0  # S: stopped within the success distance (3 m)
    lambda_progress: float = 1.0  # P: (d_0 - d_T) / d_0 along the geodesic, clipped to [-1, 1]
    # P only for a rollout that stops (one that never stops keeps min(P, 0)): with P paid to every
    # rollout, closed-loop GRPO from the study policy learned not to stop
    # (docs/experiments/2026-12-17-closed-loop-grpo-pilot.md)
    progress_needs_stop: bool = False
    lambda_spl: float = 0.5  # SPL: S * l / max(p, l), l = start geodesic distance, p = path length
    lambda_collision: float = 0.5  # C: fraction of decisions whose step collided
    # the step rewards' targets: the simulator expert's decision at each visited state
    expert_visible_stop_m: float = 0.0  # 0 = stop only on arrival (sim.expert.ExpertPolicy visible_stop_m=None)
    expert_face_turn_frac: float = 1.0
    # the expert drives each rollout until the goal is at most this far (geodesic, m), then the
    # policy takes over; the N rollouts of a group share that state and their terms (S, P, SPL,
    # C) and step rewards count from it. 0 = the policy drives from the start
    handover_m: float = 0.0


@dataclass
class GRPOConfig:
    mode: str = "offline"  # offline (the paper: recorded step inputs) | closed_loop (rollouts in the simulator)
    num_generations: int = 8  # N candidates per input (closed loop: rollouts per start state)
    inputs_per_update: int = 5  # inputs (closed loop: start states) per update
    steps: int = 1000
    lr: float = 1e-6
    weight_decay: float = 0.0  # not given by the paper
    warmup_ratio: float = 0.0
    scheduler: str = "constant"  # not given by the paper
    beta: float = 0.04  # KL to the frozen reference (k3 estimator)
    clip_eps: float = 0.2
    epochs_per_batch: int = 1  # optimisation epochs per rollout batch; >1 lets the clipped ratio act
    # Not in the paper. Weight of the decoder anchor: on every scored row the frozen decoder's
    # action from the policy's states is pulled to its action from pi_ref's states (behavior KL +
    # velocity L1), so the policy changes its actions through the text it writes, not by moving
    # the states the frozen decoder reads. 0 = off (the paper). Scores the rows the repeated way.
    decoder_anchor: float = 0.0
    # true: the encoders, projectors and modality/frame embeddings train beside the backbone, as
    # in SFT; false: they keep their SFT weights and only the backbone trains (as the paper's
    # LoRA on a pretrained model does)
    train_perception: bool = True
    lambda_mov: float = 1.0
    lambda_beh: float = 1.0
    lambda_fmt: float = 0.2
    use_mov: bool = True  # reward-component ablation switches
    use_beh: bool = True
    use_fmt: bool = True
    # R_goal (train.rewards, not in the paper): the candidate's goal claim against the record's
    # reference rationale; offline only
    use_goal: bool = False
    lambda_goal: float = 1.0
    s_v: float = 1.0
    s_omega: float = 1.0
    adv_eps: float = 1e-4
    # group (the paper, TRL's default): A = (r - mean_group) / (std_group + adv_eps);
    # none: A = r - mean_group, so a group whose candidates nearly tie keeps a near-zero advantage
    # (Dr. GRPO, Liu et al. 2025; TRL's scale_rewards="none"). Not in the paper.
    scale_rewards: str = "group"
    # all (the paper): the advantage term on every completion token; answer (not in the paper):
    # only on the tokens outside <think>..</think>, so a rationale is not reinforced for the
    # answer it came with (the KL term stays on every token)
    pg_tokens: str = "all"
    action_source: str = "decoder"  # decoder (the frozen decoder on H_rea) | parsing (the answer text)
    batched_sampling: bool = True  # False: candidates one after another, as the authors' code does
    # teacher-forced scoring of the candidates (train.scoring): shared (each prompt once per group) |
    # repeated (each candidate with its own copy of the prompt) | sequential (one at a time, the authors')
    scoring: str = "shared"
    score_batch: int = 64  # most candidates per forward pass (memory); 0 = all at once
    temperature: float = 1.0
    top_p: float = 1.0
    max_new_tokens: int = 64
    objective: str = "grpo"  # grpo | ppo | reward_sft
    # PPO baseline (value head on the policy's hidden states)
    ppo_gamma: float = 1.0
    ppo_lam: float = 0.95
    vf_coef: float = 0.5
    value_clip: float = 0.2
    value_lr: float = 1e-4
    # Reward-weighted SFT baseline: w = M * softmax(r / tau) over one greedy output per input
    reward_sft_temperature: float = 1.0
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    bf16: bool = False
    max_grad_norm: float = 1.0
    curves: bool = True  # write grpo_curves.png beside log.jsonl at the end of a run
    log_every: int = 1
    save_every: int = 100  # steps; 0 = only at the end
    keep_last: int = 2
    tensorboard: bool = True
    progress: bool = True
