"""Data-engine configuration (owned by ``mobilevla.data``).

``DataConfig`` is the ``data`` section of ``MobileVLAConfig``; ``DATA_PRESETS`` holds the
``mobilevla data generate --record`` sizes. Units: metres, seconds, radians.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..types import VelocityLimits

GRANULARITY_ORDER = ("episode", "step", "nav")


def check_goal_claim_range(value, field: str) -> None:
    """``ValueError`` naming ``field`` unless ``value`` (the template teacher's goal claim range) is
    None or a distance > 0 in metres."""
    if value is not None and not (isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0):
        raise ValueError(f"{field} must be a distance > 0 in metres or null, got {value!r}")


@dataclass
class TeacherConfig:
    """Which teacher writes the reasoning, and how the OpenAI-compatible one is reached."""

    kind: str = "template"  # template | openai
    base_url: str = "http://127.0.0.1:8000/v1"  # Gemini: https://generativelanguage.googleapis.com/v1beta/openai/
    model: str = "gemini-2.5-flash"
    api_key_env: str = "MOBILEVLA_TEACHER_API_KEY"  # the key is read from this environment variable
    concurrency: int = 4  # requests in flight at once
    timeout_s: float = 60.0  # per request
    max_retries: int = 4  # on 429, 5xx, timeouts and connection errors
    backoff_s: float = 0.5  # first retry delay; doubles each retry (with jitter), Retry-After honoured
    max_backoff_s: float = 20.0
    temperature: float = 0.2
    max_tokens: int = 512
    max_images: int = 4  # frames sent per request (the latest ones)
    cache: str = ""  # sqlite file; "" = <out>/work/teacher_cache.sqlite, "off" = no cache
    # template teacher: the goal-check layout (data.template_teacher.GOAL_CHECK_VERSION): name the
    # goal with its colour, list the objects in view, then say whether the goal is among them
    goal_check: bool = False
    # template teacher: the goal is claimed in view only this close, in metres (None: wherever the
    # simulator lists it, out to its 6 m view range; data.template_teacher)
    goal_claim_range_m: float | None = None
    # template teacher: each step / nav rationale opens with the instruction's sentence being
    # carried out ("Now: turn left at the white shelf."; tasks.instructions.current_part), from
    # the episodes' instruction parts (DataConfig.instruction_parts)
    instruction_part: bool = False

    def __post_init__(self) -> None:
        check_goal_claim_range(self.goal_claim_range_m, "teacher.goal_claim_range_m")
        if self.kind not in ("template", "openai"):
            raise ValueError(f"teacher.kind must be template or openai, got {self.kind!r}")
        if self.concurrency < 1:
            raise ValueError(f"teacher.concurrency must be >= 1, got {self.concurrency}")
        if self.max_retries < 0:
            raise ValueError(f"teacher.max_retries must be >= 0, got {self.max_retries}")


@dataclass
class QCConfig:
    """Thresholds of the four quality-control stages (Appendix B)."""

    # Action validation: the commandable range per embodiment, [lo, hi] for vx, vy, omega: the
    # simulator's robots' (sim.robots.GO2 / G1 limits). The G1's lateral range was once 0.4 m/s
    # here against the simulator's 0.5, which refused the expert's sidesteps onto the
    # manipulation site (231 of a multitask dataset's G1 step records, about 2 per trial).
    go2_limits: list[float] = field(default_factory=lambda: [-1.0, 1.5, -0.6, 0.6, -2.0, 2.0])
    g1_limits: list[float] = field(default_factory=lambda: [-0.6, 1.0, -0.5, 0.5, -1.5, 1.5])
    # Safety: planar speed above this is unsafe indoors (m/s).
    max_safe_speed: float = 1.2
    # Safety: a forward command must stop within the free distance ahead:
    # vx * horizon_s + margin_m <= obstacle_ahead_m.
    horizon_s: float = 0.5
    margin_m: float = 0.15
    # Manual stage: the automatic verifier (reasoning-action consistency, agreement with the expert).
    auto_verify: bool = True
    velocity_tolerance: float = 0.15  # |answer - expert| per component (m/s or rad/s)

    def limits(self, embodiment: str) -> VelocityLimits:
        v = {"go2": self.go2_limits, "g1": self.g1_limits}.get(embodiment)
        if v is None:
            raise ValueError(f"no velocity limits for embodiment {embodiment!r} (expected go2 or g1)")
        if len(v) != 6:
            raise ValueError(f"{embodiment}_limits must hold 6 numbers [vx_lo, vx_hi, vy_lo, vy_hi, w_lo, w_hi]")
        return VelocityLimits((v[0], v[1]), (v[2], v[3]), (v[4], v[5]))


@dataclass
class DataConfig:
    teacher: TeacherConfig = field(default_factory=TeacherConfig)
    qc: QCConfig = field(default_factory=QCConfig)
    # Granularity mix, the paper's 18K episode : 78K step : 38K navigation.
    mix: dict[str, float] = field(default_factory=lambda: {"episode": 18.0, "step": 78.0, "nav": 38.0})
    episodes: int = 40  # simulator expert episodes to annotate (train split only)
    suites: list[str] = field(default_factory=lambda: ["r2r", "rxr", "quard"])
    prompt_version: str = "v1"
    history_steps: int = 4  # state-action pairs shown with step and nav samples
    history_frames: int = 2  # extra past RGB frames with step and nav samples
    # steps between those frames (history.frame_steps; the policy's model.rgb_frame_stride; 1: consecutive)
    frame_stride: int = 1
    episode_frames: int = 6  # RGB frames sampled across the episode for episode samples
    nav_max_cm: float = 300.0  # a nav sample merges identical primitives up to this much
    nav_max_deg: float = 90.0
    # What a step / nav rationale may state: "observable" (room, objects in view, free space ahead,
    # whether the goal object is in view, the action) or "privileged" (also the route's progress,
    # the geodesic distance to the goal and the next bend, which only the simulator knows).
    step_facts: str = "observable"
    # Write the simulator's object list of each step / nav sample's current frame into its
    # record (observation.objects, schema.objects), for the model.perception=object_list variant.
    object_list: bool = False
    # per trajectory episode id, its instruction's sentences with the metres of route left once
    # each is carried out (tasks.instructions.Instruction.parts; the generated suites'
    # info["instruction_parts"]): step and nav samples then carry the current one as a fact
    instruction_parts: dict[str, list] = field(default_factory=dict)
    # an episode without such parts (QUARD, G1, an imported one) carries its task's sentence as
    # the fact instead: a G1 trial's by its phase (tasks.manipulation.g1_instruction_parts: the
    # pick, then the carry), any other its whole instruction
    task_parts: bool = False
    # a G1 step / nav sample's goal is its phase's furniture (requests.g1_phase_goals): the
    # rationale names "the purple book on the beige table" as its target and says whether the
    # beige table is in view, then, once the object is carried, the furniture it goes to; off, the
    # goal is the object itself in every phase and the target the instruction's last-named thing
    g1_phase_goals: bool = False
    # step and nav samples' history entries also carry the sentence each past step's rationale
    # named (history.history_entry's "part"), for model.history_format=nav_step_part
    history_parts: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        bad = sorted(set(self.mix) - set(GRANULARITY_ORDER))
        if bad:
            raise ValueError(f"data.mix has unknown granularities {bad}; expected {list(GRANULARITY_ORDER)}")
        if any(float(v) < 0 for v in self.mix.values()) or not any(float(v) > 0 for v in self.mix.values()):
            raise ValueError(f"data.mix weights must be >= 0 with at least one > 0, got {self.mix}")
        if self.step_facts not in ("observable", "privileged"):
            raise ValueError(f"data.step_facts must be observable or privileged, got {self.step_facts!r}")
        from ..history import check_frame_stride

        check_frame_stride(self.frame_stride, "data.frame_stride")


# `mobilevla data generate --record NAME`: train-split episodes per task family (QUARD and G1: in
# all, cycling the six QUARD tasks / the twelve G1 scenario-task pairs), the sim image size and
# the step cap per episode.
DATA_PRESETS: dict[str, dict] = {
    "smoke": {"suites": {"r2r": 3, "quard": 1}, "image_size": 64, "max_steps": 120},
    "quick": {"suites": {"r2r": 24, "rxr": 12, "quard": 24, "g1": 12}, "image_size": 64, "max_steps": 200},
}
