"""One processor for training, evaluation and serving: observation + instruction + history
(+ target) -> model inputs, and padded batches of them.

Sequence layout (one example)::

    <bos> <obs_rgb> x (T*N_rgb) <obs_depth> x N_depth <obs_point> x N_pc
    "Mode: step\\nInstruction: ...\\nHistory: [...]\\n"            <- prompt (no loss)
    <think> r </think> <answer> u </answer> <eos>                  <- target (loss, teacher forcing)

The observation placeholders mark where the projected observation tokens are spliced in
(``token_type`` 1/2/3); their embedding rows are never used.

``model.perception``: ``sensors`` (the default) reads the RGB frames, depth and points;
``object_list`` is a diagnosis variant that blanks the RGB frames and writes the simulator's
object list (``schema.objects``) as a ``Seen: ...`` line after the mode line instead. It comes
from a record's ``observation.objects`` or from an ``Observation``'s ``extras["object_list"]``
(the evaluation builds it from the simulator's step info).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..schema import OBJECTS, object_list_text
from ..schema.objects import EXTRAS_KEY as OBJECT_LIST_KEY, PERCEPTIONS
from ..types import BehaviorVocab, Observation, TaskAction
from .config import ModelConfig
from .projector import MODALITY_IDS
from .tokenizer import END_THINK, OBS_TOKENS, THINK

IGNORE = -100
OBS_KEYS = ("rgb", "depth", "points")
FEATURE_KEYS = ("rgb_features", "depth_features", "point_features")


class MobileVLAProcessor:
    def __init__(self, tokenizer, cfg: ModelConfig, vocab: BehaviorVocab):
        self.tok = tokenizer
        self.cfg = cfg
        self.vocab = vocab
        self.pad_id = int(tokenizer.pad_token_id)
        self.bos_id = tokenizer.bos_token_id
        self.eos_id = int(tokenizer.eos_token_id)
        self.obs_ids = {m: int(tokenizer.convert_tokens_to_ids(t)) for m, t in OBS_TOKENS.items()}
        self.n_tokens = {"rgb": cfg.rgb_frames * cfg.rgb_tokens, "depth": cfg.depth_tokens, "point": cfg.point_tokens}
        if getattr(cfg, "history_format", "json") not in HISTORY_FORMATS:
            raise ValueError(f"model.history_format must be one of {list(HISTORY_FORMATS)}, got {cfg.history_format!r}")
        if getattr(cfg, "prompt_layout", "instruction_last") not in PROMPT_LAYOUTS:
            raise ValueError(f"model.prompt_layout must be one of {list(PROMPT_LAYOUTS)}, got {cfg.prompt_layout!r}")
        perception = getattr(cfg, "perception", "sensors")
        if perception not in PERCEPTIONS:
            raise ValueError(f"model.perception must be one of {list(PERCEPTIONS)}, got {perception!r}")
        self.object_list = perception == "object_list"

    @property
    def num_obs_tokens(self) -> int:
        return sum(self.n_tokens.values())

    # ------------------------------------------------------------------ observations
    def prepare_observation(self, obs: Observation) -> dict[str, torch.Tensor]:
        """Observation -> rgb (T,3,S,S) [0,1], depth (1,S,S) [0,1], points (N,C) metres."""
        c, S, T = self.cfg, self.cfg.image_size, self.cfg.rgb_frames
        rgb = torch.from_numpy(np.ascontiguousarray(obs.rgb[-T:])).permute(0, 3, 1, 2).float() / 255.0
        rgb = _resize(rgb, S, "bilinear")
        if rgb.shape[0] < T:  # too little history: repeat the oldest frame
            rgb = torch.cat([rgb[:1].expand(T - rgb.shape[0], -1, -1, -1), rgb], 0)
        if obs.depth is not None:
            d = torch.from_numpy(np.ascontiguousarray(obs.depth[-1]))[None, None]
            depth = _resize(_norm_depth(d, c.depth_max_m), S, "area")[0]
        else:
            depth = torch.zeros(1, S, S)
        return {"rgb": rgb, "depth": depth, "points": self._points(obs.points)}

    def _points(self, p: np.ndarray | None) -> torch.Tensor:
        C, N = self.cfg.point_channels, self.cfg.num_points
        if p is None or len(p) == 0:
            return torch.zeros(N, C)
        t = torch.from_numpy(np.ascontiguousarray(p, dtype=np.float32))
        t = t[:, :C] if t.shape[1] >= C else F.pad(t, (0, C - t.shape[1]))
        if len(t) >= N:  # deterministic, evenly spread subset
            t = t[torch.linspace(0, len(t) - 1, N).round().long()]
        else:  # cyclic repeat
            t = t[torch.arange(N) % len(t)]
        return t

    def load_record_observation(self, observation: dict[str, dict[str, Any]], root: str | Path) -> dict[str, torch.Tensor]:
        """The authors' ``observation`` field -> tensors. ``features`` .npy are cached encoder
        outputs ([tokens, C] or [frames, tokens, C]); ``paths`` are images / .npy arrays."""
        root = Path(root)
        c, S, T = self.cfg, self.cfg.image_size, self.cfg.rgb_frames
        out: dict[str, torch.Tensor] = {}
        for mod, spec in observation.items():
            if mod == OBJECTS:
                out[OBJECT_LIST_KEY] = spec  # not a tensor: encode() takes it out
                continue
            if "features" in spec:
                a = np.load(root / spec["features"], allow_pickle=False).astype(np.float32)
                f = torch.from_numpy(a)
                key = {"rgb": "rgb_features", "depth": "depth_features", "point": "point_features"}[mod]
                if mod == "rgb":
                    f = f[None] if f.dim() == 2 else f  # (frames, tokens, C)
                    f = f[-T:]
                    if f.shape[0] < T:
                        f = torch.cat([f[:1].expand(T - f.shape[0], -1, -1), f], 0)
                elif f.dim() == 3:
                    f = f[-1]  # current frame
                out[key] = f
                continue
            paths = [root / p for p in spec["paths"]]
            if mod == "rgb":
                frames = np.stack([_load_image(p) for p in paths[-T:]])
                out.update({"rgb": self.prepare_observation(Observation(rgb=frames))["rgb"]})
            elif mod == "depth":
                d = torch.from_numpy(np.load(paths[-1], allow_pickle=False).astype(np.float32))[None, None]
                out["depth"] = _resize(_norm_depth(d, c.depth_max_m), S, "area")[0]
            else:
                out["points"] = self._points(np.load(paths[-1], allow_pickle=False).astype(np.float32))
        if "rgb" not in out and "rgb_features" not in out:
            out["rgb"] = torch.zeros(T, 3, S, S)
        if "depth" not in out and "depth_features" not in out:
            out["depth"] = torch.zeros(1, S, S)
        if "points" not in out and "point_features" not in out:
            out["points"] = torch.zeros(c.num_points, c.point_channels)
        return out

    # ------------------------------------------------------------------ text
    def history_text(self, history: Any) -> str:
        """History as one line; empty for none. ``model.history_format``: ``json`` writes the
        authors' state-action pairs verbatim (``History: <compact JSON>``); ``nav`` writes only
        each pair's executed command (``History: move forward 20 cm; turn left 15 degrees``),
        about a seventh of the tokens and without world-frame poses; ``nav_step`` adds the index
        of the step being decided, i.e. the time since the instruction was given
        (``History (step 12): ...``), which the last few commands alone do not show;
        ``nav_step_part`` adds the instruction's sentence the last step was carrying out, its
        entry's ``part`` (``History (step 12; now: turn left at the black counter.): ...``): where
        on the route the policy is, carried from one step to the next. ``json`` leaves ``part``
        out (the authors' pairs have none). ``model.history_behaviors`` names, in the nav formats, each
        entry's behavior other than locomotion and stop ("transport: move forward 25 cm")."""
        if history is None or history == [] or history == "":
            return ""
        fmt = getattr(self.cfg, "history_format", "json")
        if isinstance(history, str):
            h = history
        elif fmt in ("nav", "nav_step", "nav_step_part") and isinstance(history, list) and all(isinstance(e, dict) for e in history):
            h = "; ".join(_nav_of(e, getattr(self.cfg, "history_behaviors", False)) for e in history)
            last = history[-1].get("step")
            if fmt != "nav" and isinstance(last, (int, float)) and not isinstance(last, bool):
                part = history[-1].get("part") if fmt == "nav_step_part" else None
                now = f"; now: {part}" if isinstance(part, str) and part else ""
                return f"History (step {int(last) + 1}{now}): {h}\n"
        elif fmt in HISTORY_FORMATS:
            if isinstance(history, list):
                history = [{k: v for k, v in e.items() if k != "part"} if isinstance(e, dict) else e for e in history]
            h = json.dumps(history, ensure_ascii=False, separators=(",", ":"))
        else:
            raise ValueError(f"model.history_format must be one of {list(HISTORY_FORMATS)}, got {fmt!r}")
        return f"History: {h}\n"

    def prompt_parts(self, instruction: str, history: Any = None, granularity: str = "step") -> tuple[str, str, str]:
        """(mode line, history line, instruction line); the history is empty for none."""
        return f"Mode: {granularity}\n", self.history_text(history), f"Instruction: {instruction.strip()}\n"

    def prompt_text(self, instruction: str, history: Any = None, granularity: str = "step") -> str:
        """The prompt after the observation tokens, in the order of ``model.prompt_layout``:
        ``instruction_last`` (mode, history, instruction) or ``history_last`` (mode,
        instruction, history)."""
        mode, hist, ins = self.prompt_parts(instruction, history, granularity)
        return mode + self._in_layout_order(hist, ins)

    def _in_layout_order(self, hist, ins):
        """History and instruction (texts or token lists) concatenated in ``model.prompt_layout``'s order."""
        return hist + ins if getattr(self.cfg, "prompt_layout", "instruction_last") == "instruction_last" else ins + hist

    def _ids(self, text: str) -> list[int]:
        return list(self.tok(text, add_special_tokens=False).input_ids)

    def encode(
        self,
        obs: Observation | dict[str, torch.Tensor],
        instruction: str,
        history: Any = None,
        target: str | None = None,
        action: TaskAction | None = None,
        granularity: str = "step",
    ) -> dict[str, Any]:
        """One example: token ids, labels, token types, the target's reasoning mask, the
        observation tensors and the action targets (with their validity masks)."""
        if isinstance(obs, Observation):
            objects, obs_t = obs.extras.get(OBJECT_LIST_KEY), self.prepare_observation(obs)
        else:
            obs_t = dict(obs)
            objects = obs_t.pop(OBJECT_LIST_KEY, None)
        seen_ids: list[int] = []
        if self.object_list:
            if objects is None:
                raise ValueError("model.perception=object_list needs the simulator's object list: a record's observation.objects "
                                 "(data.object_list=true) or Observation.extras['object_list'] (closed loop in the simulator); "
                                 "a robot has none")
            seen_ids = self._ids(object_list_text(objects))
            if "rgb" in obs_t:
                obs_t["rgb"] = torch.zeros_like(obs_t["rgb"])  # the object list replaces the images
            if "rgb_features" in obs_t:
                obs_t["rgb_features"] = torch.zeros_like(obs_t["rgb_features"])
        head = ([self.bos_id] if self.bos_id is not None else []) + [
            self.obs_ids[m] for m in ("rgb", "depth", "point") for _ in range(self.n_tokens[m])
        ]
        ttype = [0] * (len(head) - self.num_obs_tokens) + [
            MODALITY_IDS[m] for m in ("rgb", "depth", "point") for _ in range(self.n_tokens[m])
        ]
        mode, hist, ins = self.prompt_parts(instruction, history, granularity)
        mode_ids, ins_ids = self._ids(mode) + seen_ids, self._ids(ins)
        hist_ids = self._ids(hist) if hist else []
        tgt_ids, rea = ([], [])
        if target is not None:
            tgt_ids, rea = self._target_ids(target)
        budget = self.cfg.max_seq_len - len(head) - len(mode_ids) - len(ins_ids) - len(tgt_ids)
        if budget < 0:
            raise ValueError(
                f"example does not fit model.max_seq_len={self.cfg.max_seq_len}: {len(head)} observation tokens, "
                f"{len(mode_ids) + len(ins_ids)} instruction tokens, {len(tgt_ids)} target tokens"
            )
        if len(hist_ids) > budget:  # keep the most recent history
            hist_ids = hist_ids[len(hist_ids) - budget :]
        prompt = head + mode_ids + self._in_layout_order(hist_ids, ins_ids)
        ids = prompt + tgt_ids
        ex: dict[str, Any] = {
            "input_ids": torch.tensor(ids, dtype=torch.long),
            "labels": torch.tensor([IGNORE] * len(prompt) + tgt_ids, dtype=torch.long),
            "token_type": torch.tensor(ttype + [0] * (len(ids) - len(ttype)), dtype=torch.long),
            "reasoning_mask": torch.tensor([False] * len(prompt) + rea, dtype=torch.bool),
            "prompt_len": len(prompt),
        }
        ex.update(obs_t)
        vel, beh, ml, mb = torch.zeros(3), IGNORE, 0.0, 0.0
        if action is not None:
            if action.is_finite():
                vel, ml = torch.tensor(action.velocity, dtype=torch.float32), 1.0
            if action.behavior in self.vocab:
                beh, mb = self.vocab.index(action.behavior), 1.0
        ex.update(velocity=vel, behavior=torch.tensor(beh), loc_mask=torch.tensor(ml), beh_mask=torch.tensor(mb))
        return ex

    def encode_record(self, record, root: str | Path | None = None, with_target: bool = True) -> dict[str, Any]:
        """A ``CoTRecord`` -> example; paths resolve against ``root`` (the JSONL's folder)."""
        obs = self.load_record_observation(record.observation, root or ".")
        return self.encode(
            obs, record.instruction, record.history, target=record.output if with_target else None,
            action=record.action, granularity=record.granularity,
        )

    def _target_ids(self, target: str) -> tuple[list[int], list[bool]]:
        """Target ids (+ eos) and the mask of tokens strictly inside <think>...</think>."""
        enc = self.tok(target, add_special_tokens=False, return_offsets_mapping=True)
        ids = list(enc.input_ids) + [self.eos_id]
        a = target.find(THINK)
        b = target.find(END_THINK)
        mask = [False] * len(ids)
        if a >= 0 and b > a:
            lo, hi = a + len(THINK), b
            for i, (s, e) in enumerate(enc.offset_mapping):
                mask[i] = e > s and s >= lo and e <= hi
        return ids, mask

    def with_completion(self, example: dict[str, Any], completion: torch.Tensor | Sequence[int], reasoning_mask: torch.Tensor | Sequence[bool] | None = None) -> dict[str, Any]:
        """A prompt-only example + generated token ids -> a teacher-forced example whose labels
        are the completion (GRPO: log-probs of sampled outputs under the policy / reference).
        ``reasoning_mask`` (per completion token) defaults to none."""
        comp = torch.as_tensor(list(completion) if not torch.is_tensor(completion) else completion, dtype=torch.long).cpu()
        n = len(comp)
        rea = torch.zeros(n, dtype=torch.bool) if reasoning_mask is None else torch.as_tensor(reasoning_mask, dtype=torch.bool).cpu()[:n]
        P = int(example.get("prompt_len", len(example["input_ids"])))
        ex = dict(example)
        ex["input_ids"] = torch.cat([example["input_ids"][:P], comp])
        ex["labels"] = torch.cat([torch.full((P,), IGNORE, dtype=torch.long), comp])
        ex["token_type"] = torch.cat([example["token_type"][:P], torch.zeros(n, dtype=torch.long)])
        ex["reasoning_mask"] = torch.cat([torch.zeros(P, dtype=torch.bool), rea])
        return ex

    # ------------------------------------------------------------------ batching
    def collate(self, examples: Sequence[dict[str, Any]], padding_side: str = "right", pad_to: int | None = None) -> dict[str, torch.Tensor]:
        """Pad to the longest example, or to ``pad_to`` tokens. ``right`` for training, ``left``
        for generation."""
        if not examples:
            raise ValueError("collate needs at least one example")
        L = max(len(e["input_ids"]) for e in examples)
        if pad_to is not None:
            if pad_to < L:
                raise ValueError(f"collate: pad_to={pad_to} is shorter than the longest example ({L} tokens)")
            L = int(pad_to)
        fill = {"input_ids": self.pad_id, "labels": IGNORE, "token_type": 0, "reasoning_mask": False}
        out: dict[str, torch.Tensor] = {}
        for k, v in fill.items():
            rows = []
            for e in examples:
                t = e[k]
                pad = (L - len(t), 0) if padding_side == "left" else (0, L - len(t))
                rows.append(F.pad(t.to(torch.long), pad, value=int(v)).to(t.dtype))
            out[k] = torch.stack(rows)
        am = []
        for e in examples:
            n = len(e["input_ids"])
            m = torch.ones(n, dtype=torch.long)
            am.append(F.pad(m, (L - n, 0) if padding_side == "left" else (0, L - n)))
        out["attention_mask"] = torch.stack(am)
        for k in OBS_KEYS + FEATURE_KEYS + ("velocity", "behavior", "loc_mask", "beh_mask"):
            have = [k in e for e in examples]
            if any(have) and not all(have):
                raise ValueError(f"collate: {k!r} is present in some examples and missing in others")
            if all(have):
                out[k] = torch.stack([e[k] for e in examples])
        return out


HISTORY_FORMATS = ("json", "nav", "nav_step", "nav_step_part")
PROMPT_LAYOUTS = ("instruction_last", "history_last")


def _nav_of(entry: dict[str, Any], behaviors: bool = False) -> str:
    """One history entry as its executed command: ``nav_action``, else the action itself;
    ``behaviors``: the command after the entry's behavior when that is neither locomotion nor
    stop ("transport: move forward 25 cm")."""
    a = entry.get("action") or {}
    if entry.get("nav_action"):
        b = a.get("behavior")
        if behaviors and isinstance(b, str) and b not in ("locomotion", "stop"):
            return f"{b}: {entry['nav_action']}"
        return str(entry["nav_action"])
    v = a.get("velocity") or [0.0, 0.0, 0.0]
    return f"{a.get('behavior', 'locomotion')} ({', '.join(f'{float(x):.2f}' for x in v)})"


def _norm_depth(d: torch.Tensor, max_m: float) -> torch.Tensor:
    d = torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    return d.clamp(0.0, max_m) / max_m


def _resize(x: torch.Tensor, S: int, mode: str) -> torch.Tensor:
    if x.shape[-2:] == (S, S):
        return x
    if mode == "bilinear":
        return F.interpolate(x, size=(S, S), mode="bilinear", align_corners=False, antialias=True)
    return F.interpolate(x, size=(S, S), mode="area")


def _load_image(p: Path) -> np.ndarray:
    if p.suffix.lower() == ".npy":
        a = np.load(p, allow_pickle=False)
    else:
        from PIL import Image

        with Image.open(p) as im:
            a = np.asarray(im.convert("RGB"))
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255).astype(np.uint8) if a.max() <= 1.0 else a.astype(np.uint8)
    return a
