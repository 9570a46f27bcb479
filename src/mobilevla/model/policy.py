"""MobileVLAPolicy: encode observations -> reason with the backbone -> decode the action.

Shapes (tiny preset: d = 256, T = 2 frames, budgets 16/8/8 -> N_obs = 48):
  rgb (B,T,3,S,S) -> encoder per frame -> projector -> (B, T*16, d) + frame + type embeddings
  depth (B,1,S,S) -> (B, 8, d);  points (B,N,C) -> (B, 8, d)
  spliced into the token embeddings at the observation slots -> backbone -> H (B, L, d)
  decoder: K = [H_obs (B,48,d); H_rea (B,L_r,d)] -> (Vx, Vy, omega), behavior logits
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..schema import FormatError, parse_output
from ..types import BehaviorVocab, Observation, PolicyOutput, TaskAction
from .backbone import TINY, apply_lora, build_backbone, lm_parts, navila_layout
from .checkpoint import (
    CONFIG,
    CheckpointError,
    compare_tensors,
    load_tensors,
    read_behaviors,
    read_metadata,
    read_policy_config,
    write_checkpoint,
)
from .decoder import DecoderOutput, build_decoder
from .encoders import build_encoders
from .generation import GenerationOutput, StopSpec, generate
from .parsing import parse_action
from .processor import IGNORE, MobileVLAProcessor
from .projector import ModalityProjector
from .tokenizer import END_THINK, THINK, load_tokenizer, train_tokenizer

STAGES = ("long_sft", "action_sft", "grpo", "inference")
MODS = ("rgb", "depth", "point")
_BATCH_KEY = {"rgb": "rgb", "depth": "depth", "point": "points"}
_FEAT_KEY = {"rgb": "rgb_features", "depth": "depth_features", "point": "point_features"}


# Batch-invariant acting (``MobileVLAPolicy.act_batch``): every model call has exactly
# INVARIANT_ROWS rows (short calls are filled with copies of a real row) and a prompt length
# that depends only on each row's own length (rounded up past the next multiple of
# PROMPT_BUCKET, so every row has some left padding and the masked attention path is always
# taken). A CPU GEMM's row results do not depend on the other rows once the shape is fixed (a
# one-row GEMV is summed in another order), so a row's greedy decision is the same whichever
# rows share its call: lockstep evaluation gives the same actions at any batch size.
INVARIANT_ROWS = 16
PROMPT_BUCKET = 32


def invariant_chunks(lengths: Sequence[int], rows: int = INVARIANT_ROWS, bucket: int = PROMPT_BUCKET) -> list[tuple[int, list[int]]]:
    """``[(padded prompt length, row indices)]``: rows grouped by their bucket, at most ``rows``
    per chunk, in input order within a bucket."""
    groups: dict[int, list[int]] = {}
    for i, n in enumerate(lengths):
        groups.setdefault((int(n) // bucket + 1) * bucket, []).append(i)
    return [(L, idx[c:c + rows]) for L, idx in sorted(groups.items()) for c in range(0, len(idx), rows)]


def pack(h: torch.Tensor, mask: torch.Tensor, length: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Gather the masked positions of each row to the front. (B, L, d), (B, L) ->
    (B, L', d), (B, L') with L' = the largest count (at least 1), or ``length`` when given
    (a fixed width, so that a row's result does not depend on the other rows)."""
    B, L, d = h.shape
    mask = mask.bool()
    n = mask.sum(1)  # (B,)
    Lp = max(int(n.max()) if B else 0, 1) if length is None else max(int(length), 1)
    if length is not None and L < Lp:
        h = F.pad(h, (0, 0, 0, Lp - L))
        mask = F.pad(mask, (0, Lp - L))
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :Lp]  # masked first
    order = order if order.shape[1] == Lp else F.pad(order, (0, Lp - order.shape[1]))
    out = h.gather(1, order[..., None].expand(-1, -1, d))
    valid = torch.arange(Lp, device=h.device)[None] < n[:, None]
    return out * valid[..., None].to(out.dtype), valid


class MobileVLAPolicy(nn.Module):
    def __init__(self, cfg, tokenizer, lm: nn.Module, encoders: nn.ModuleDict, vocab: BehaviorVocab):
        super().__init__()
        self.cfg = cfg
        m = cfg.model
        self.tokenizer = tokenizer
        self.vocab = vocab
        self.lm = lm
        self.encoders = encoders
        d = m.hidden_size
        budgets = {"rgb": m.rgb_tokens, "depth": m.depth_tokens, "point": m.point_tokens}
        self.projectors = nn.ModuleDict(
            {
                mod: ModalityProjector(m.rgb_projector if mod == "rgb" else "mlp", encoders[mod].out_dim, d, budgets[mod], encoders[mod].grid)
                for mod in MODS
            }
        )
        self.type_embed = nn.Embedding(4, d)  # 1 rgb, 2 depth, 3 point (0 unused: text)
        self.frame_embed = nn.Embedding(m.rgb_frames, d)
        nn.init.normal_(self.type_embed.weight, std=0.02)
        nn.init.normal_(self.frame_embed.weight, std=0.02)
        self.decoder = build_decoder(d, len(vocab), m.decoder)
        self.processor = MobileVLAProcessor(tokenizer, m, vocab)
        self.stop = StopSpec(tokenizer)
        self.action_interface = m.action_interface
        # rows per batch-invariant model call in act_batch (INVARIANT_ROWS); 0: one call over the
        # rows as given (faster for a single row, but its result then depends on the batch)
        self.invariant_rows = INVARIANT_ROWS
        self.stage = "action_sft"
        self.set_stage("action_sft")

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, cfg, tokenizer=None, corpus=None) -> "MobileVLAPolicy":
        """Build from a ``PolicyConfig`` (or a ``MobileVLAConfig``, which has its fields). Tiny: trains a BPE on ``corpus`` unless a tokenizer
        is given. Local backbone: its tokenizer, weights, and (NaVILA) vision tower and
        projector, from local files only; LoRA applied when ``model.lora.enabled``."""
        m = cfg.model
        if tokenizer is None:
            if m.backbone == TINY:
                tokenizer = train_tokenizer(corpus, vocab_size=m.vocab_size)
            else:
                from .backbone import llm_dir

                tokenizer = load_tokenizer(m.tokenizer or llm_dir(m))
        torch.manual_seed(cfg.seed)
        lm = build_backbone(m, tokenizer)
        if m.lora.enabled:
            lm = apply_lora(lm, m.lora)
        encoders = build_encoders(m)
        pol = cls(cfg, tokenizer, lm, encoders, BehaviorVocab(cfg.behaviors))
        lay = navila_layout(m.backbone)
        if lay is not None and lay["mm_projector"] is not None and m.rgb_projector == "navila_downsample":
            pol._load_navila_projector(lay["mm_projector"])
        pol.set_stage("action_sft")
        return pol

    def _load_navila_projector(self, d: Path) -> None:
        from safetensors.torch import load_file

        files = sorted(Path(d).glob("*.safetensors"))
        if not files:
            raise FileNotFoundError(f"{d}: NaVILA mm_projector/ holds no .safetensors file")
        sd: dict[str, torch.Tensor] = {}
        for f in files:
            sd.update(load_file(str(f)))
        proj = self.projectors["rgb"].proj
        want = {k: v.shape for k, v in proj.state_dict().items()}
        probs = compare_tensors(want, sd, str(d))
        if probs:
            raise CheckpointError("; ".join(probs))
        proj.load_state_dict({k: v.float() for k, v in sd.items()})

    @property
    def device(self) -> torch.device:
        return self.type_embed.weight.device

    @property
    def hidden_size(self) -> int:
        return self.cfg.model.hidden_size

    # ------------------------------------------------------------------ stages
    def set_stage(self, stage: str, *, train_perception: bool = True) -> None:
        """requires_grad per training stage (the paper's SFT and GRPO recipes).

        long_sft: encoders (pretrained ones only when ``freeze_encoders`` is false), projectors,
        modality/frame embeddings, backbone (LoRA parameters only when LoRA is enabled).
        action_sft: the same plus the decoder. grpo: as long_sft (the decoder stays fixed).
        inference: nothing. ``train_perception=False`` keeps the encoders, projectors and
        modality/frame embeddings fixed as well: only the backbone trains."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGES)}")
        self.stage = stage
        for p in self.parameters():
            p.requires_grad_(False)
        if stage == "inference":
            return
        if train_perception:
            self._train_perception()
        for n, p in self.lm.named_parameters():
            if not self.cfg.model.lora.enabled or "lora_" in n:
                p.requires_grad_(True)
        if stage == "action_sft":
            for p in self.decoder.parameters():
                p.requires_grad_(True)

    def _train_perception(self) -> None:
        for enc in self.encoders.values():
            # freeze_encoders freezes pretrained encoders; one initialised at random (the tiny
            # ones, the built-in point transformer without weights) always trains
            if not (self.cfg.model.freeze_encoders and getattr(enc, "pretrained", False)):
                for p in enc.parameters():
                    p.requires_grad_(True)
        for mod in (self.projectors, self.type_embed, self.frame_embed):
            for p in mod.parameters():
                p.requires_grad_(True)

    def trainable_parameter_names(self) -> list[str]:
        return [n for n, p in self.named_parameters() if p.requires_grad]

    # ------------------------------------------------------------------ encoding
    def encode_observations(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """-> (B, N_obs, d): rgb frames (oldest first), depth, point tokens, with embeddings."""
        parts = []
        for mod in MODS:
            proj = self.projectors[mod]
            pdtype = next(proj.parameters()).dtype
            fk = _FEAT_KEY[mod]
            if fk in batch:
                z = batch[fk].to(self.device, pdtype)  # cached encoder outputs
                if z.shape[-1] != self.encoders[mod].out_dim:
                    raise ValueError(f"{fk} has {z.shape[-1]} channels, the {mod} encoder produces {self.encoders[mod].out_dim}")
            else:
                x = batch[_BATCH_KEY[mod]].to(self.device)
                enc = self.encoders[mod]
                if mod == "rgb":
                    x = x.flatten(0, 1)  # (B*T, 3, S, S)
                frozen = not any(p.requires_grad for p in enc.parameters())
                with torch.set_grad_enabled(torch.is_grad_enabled() and not frozen):
                    z = enc(x.to(next(enc.parameters()).dtype))
                z = z.to(pdtype)
            if mod == "rgb":
                B = batch["input_ids"].shape[0]
                T = self.cfg.model.rgb_frames
                z = z.reshape(B * T, -1, z.shape[-1])
                tok = proj(z)  # (B*T, n, d)
                n = tok.shape[1]
                tok = tok.view(B, T, n, -1) + self.frame_embed.weight[None, :, None]  # (B, T, n, d)
                tok = tok.reshape(B, T * n, -1)
            else:
                tok = proj(z)  # (B, n, d)
            parts.append(tok + self.type_embed.weight[{"rgb": 1, "depth": 2, "point": 3}[mod]])
        return torch.cat(parts, 1)  # (B, N_obs, d)

    def embed_inputs(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Token embeddings with the observation slots replaced: (B, L, d)."""
        ids = batch["input_ids"].to(self.device)
        slots = batch["token_type"].to(self.device) > 0  # (B, L)
        emb_layer = self.lm.get_input_embeddings()
        emb = emb_layer(torch.where(slots, torch.full_like(ids, self.processor.pad_id), ids))
        obs = self.encode_observations(batch).to(emb.dtype)  # (B, N_obs, d)
        if int(slots.sum()) != obs.shape[0] * obs.shape[1]:
            raise ValueError(f"batch has {int(slots.sum())} observation slots, the encoders produced {obs.shape[0] * obs.shape[1]} tokens")
        return emb.masked_scatter(slots[..., None], obs)

    # ------------------------------------------------------------------ training forward
    def forward(self, batch: dict[str, torch.Tensor], lambda_omega: float = 0.5, run_decoder: bool | None = None, return_logits: bool = False,
                logit_temperature: float = 1.0) -> dict[str, Any]:
        """Teacher-forced pass. H_obs = states at the observation tokens, H_rea = states at the
        target's reasoning tokens. Losses: ``loss_cot`` (mean CE over target tokens),
        ``loss_loc = |v - v*|_1 + lambda_omega |w - w*|`` and ``loss_beh`` (CE), each a mean over
        the samples whose target exists (m_loc, m_beh) and 0 when there are none.
        ``logit_temperature``: ``token_logprobs`` (and ``loss_cot``) are those of
        softmax(logits / temperature), the distribution GRPO samples from at that temperature."""
        if logit_temperature <= 0:
            raise ValueError(f"logit_temperature must be positive, got {logit_temperature}")
        dev = self.device
        _, body, head = lm_parts(self.lm)
        embeds = self.embed_inputs(batch)
        am = batch["attention_mask"].to(dev)
        hs = body(inputs_embeds=embeds, attention_mask=am, use_cache=False).last_hidden_state  # (B, L, d)
        labels = batch["labels"].to(dev)
        tgt = labels[:, 1:]  # (B, L-1)
        sel = tgt != IGNORE
        out: dict[str, Any] = {}
        h_sel = hs[:, :-1][sel]  # (n, d)
        logits = head(h_sel).float()  # (n, V)
        logp = (logits if logit_temperature == 1.0 else logits / logit_temperature).log_softmax(-1)
        tok_lp = logp.gather(-1, tgt[sel][:, None])[:, 0]  # (n,)
        token_logprobs = torch.zeros(labels.shape, dtype=tok_lp.dtype, device=dev)
        token_logprobs[:, 1:][sel] = tok_lp
        out["token_logprobs"] = token_logprobs  # (B, L)
        out["loss_cot"] = -tok_lp.mean() if tok_lp.numel() else hs.sum() * 0.0
        out["n_tokens"] = int(sel.sum())
        if return_logits:
            out["logits"] = head(hs).float()  # (B, L, V)
        out["hidden"] = hs
        if run_decoder is None:
            run_decoder = "loc_mask" in batch and bool((batch["loc_mask"] + batch["beh_mask"]).sum() > 0)
        if run_decoder:
            dec = self.decoder(*self.decoder_inputs(hs, batch))
            out["velocity"], out["behavior_logits"] = dec.velocity, dec.behavior_logits
            out.update(self.action_losses(dec, batch, lambda_omega))
        return out

    def decoder_inputs(self, hs: torch.Tensor, batch: dict[str, torch.Tensor]):
        """Teacher-forced decoder inputs from backbone states ``hs`` (B, L, d): H_obs at the
        observation slots (B, N_obs, d), H_rea at the target's reasoning tokens (B, L_r, d),
        with their validity masks. Instruction, answer and padding positions are never taken."""
        tt = batch["token_type"].to(hs.device)
        B = hs.shape[0]
        h_obs = hs[tt > 0].view(B, -1, hs.shape[-1])  # (B, N_obs, d)
        h_rea, rmask = pack(hs, batch["reasoning_mask"].to(hs.device))  # (B, L_r, d)
        return h_obs, torch.ones(h_obs.shape[:2], dtype=torch.bool, device=hs.device), h_rea, rmask

    def action_losses(self, dec: DecoderOutput, batch: dict[str, torch.Tensor], lambda_omega: float = 0.5) -> dict[str, Any]:
        dev = dec.velocity.device
        v = dec.velocity.float()
        vt = batch["velocity"].to(dev).float()
        ml = batch["loc_mask"].to(dev).float()
        mb = batch["beh_mask"].to(dev).float()
        per_loc = (v[:, :2] - vt[:, :2]).abs().sum(-1) + lambda_omega * (v[:, 2] - vt[:, 2]).abs()  # (B,)
        beh = batch["behavior"].to(dev).clamp(min=0)
        per_beh = F.cross_entropy(dec.behavior_logits.float(), beh, reduction="none")  # (B,)
        return {
            "loss_loc": (per_loc * ml).sum() / ml.sum().clamp(min=1.0),
            "loss_beh": (per_beh * mb).sum() / mb.sum().clamp(min=1.0),
            "n_loc": int(ml.sum()),
            "n_beh": int(mb.sum()),
        }

    # ------------------------------------------------------------------ generation
    @torch.no_grad()
    def generate(self, batch: dict[str, torch.Tensor], max_new_tokens: int | None = None, sample: bool = False, temperature: float = 1.0, top_p: float = 1.0, generator: torch.Generator | None = None, num_repeats: int = 1,
                 goal_claim_min_prob: float | None = None, stop_after_reasoning: bool = False) -> GenerationOutput:
        """``batch`` from ``processor.collate(..., padding_side="left")`` without targets.
        ``num_repeats`` = N: each prompt is encoded and prefilled once and continued by N rows.
        ``goal_claim_min_prob``: the goal claim's confidence floor (``generation.GoalClaimRule``;
        None: the model config's ``goal_claim_min_prob``). ``stop_after_reasoning``: stop each row
        at ``</think>`` (``generation.generate``)."""
        t0 = time.perf_counter()
        embeds = self.embed_inputs(batch)
        t1 = time.perf_counter()
        g = generate(
            self.lm, self.tokenizer, embeds, batch["attention_mask"].to(self.device), batch["token_type"].to(self.device) > 0,
            max_new_tokens=max_new_tokens or self.cfg.model.max_new_tokens, sample=sample, temperature=temperature,
            top_p=top_p, generator=generator, stop=self.stop, num_repeats=num_repeats,
            goal_claim_min_prob=self.cfg.model.goal_claim_min_prob if goal_claim_min_prob is None else goal_claim_min_prob,
            stop_after_reasoning=stop_after_reasoning,
        )
        g.timing_ms = {"encode": (t1 - t0) * 1e3, **g.timing_ms}
        return g

    def decode_actions(self, g: GenerationOutput, reasoning_width: int | None = None) -> DecoderOutput:
        """The decoder on H_obs (prefill) and H_rea (states of generated reasoning tokens);
        ``reasoning_width``: pad H_rea to this many slots (batch-invariant acting)."""
        h_rea, rmask = pack(g.hidden, g.reasoning_mask, reasoning_width)
        return self.decoder(g.obs_hidden, g.obs_mask, h_rea, rmask)

    # ------------------------------------------------------------------ acting
    @torch.inference_mode()
    def act(self, observation: Observation, instruction: str, history: Any = None, sample: bool = False, granularity: str = "step",
            embodiment: str | None = None, **gen_kwargs) -> PolicyOutput:
        return self.act_batch([observation], [instruction], [history], sample=sample, granularity=granularity,
                              embodiments=[embodiment], **gen_kwargs)[0]

    def behavior_mask(self, embodiments: Sequence[str | None]) -> torch.Tensor:
        """(B, K) bool: True where behavior k of the vocabulary is available to row b's embodiment
        (``sim.robots``: the robot's skills; the Go2 crawls, the G1 reaches, grasps, lifts,
        transports and places); a row without an embodiment (None) allows every behavior."""
        from ..sim.robots import ROBOTS

        mask = torch.ones(len(embodiments), len(self.vocab), dtype=torch.bool)
        for b, e in enumerate(embodiments):
            if e is None:
                continue
            if e not in ROBOTS:
                raise ValueError(f"act_batch: embodiment {e!r} of row {b} is not a robot (expected one of {sorted(ROBOTS)})")
            mask[b] = torch.tensor([n in ROBOTS[e].skills for n in self.vocab.names])
            if not mask[b].any():
                raise ValueError(f"act_batch: none of the behaviors {list(self.vocab.names)} is available to {e!r}")
        return mask

    @torch.inference_mode()
    def act_batch(self, observations: Sequence[Observation], instructions: Sequence[str], histories: Sequence[Any] | None = None, sample: bool = False, granularity: str = "step",
                  embodiments: Sequence[str | None] | None = None, write_answer: bool = True, **gen_kwargs) -> list[PolicyOutput]:
        """One decision per row. ``embodiments``: each row's robot (``sim.robots`` name), else the
        observation's ``extras["embodiment"]``; the action's behavior is then one that robot has
        (the decoder's logits of the others are masked out; the parsing interface reads another
        robot's behavior as an unknown one, ``model.parsing``: stop unless the answer holds a
        navigation command); None: unrestricted. ``write_answer`` False (decoder interface only):
        generation stops at ``</think>``; the action is the same (the decoder reads the reasoning
        states only), the output's ``answer`` is empty and ``well_formed`` says whether the
        reasoning was closed; about a fifth fewer tokens per decision."""
        if len(observations) != len(instructions):
            raise ValueError(f"act_batch: {len(observations)} observations but {len(instructions)} instructions")
        if embodiments is not None and len(embodiments) != len(observations):
            raise ValueError(f"act_batch: {len(observations)} observations but {len(embodiments)} embodiments")
        histories = list(histories) if histories is not None else [None] * len(observations)
        robots = [e if e is not None else (o.extras or {}).get("embodiment")
                  for e, o in zip(embodiments if embodiments is not None else [None] * len(observations), observations)]
        allowed = self.behavior_mask(robots)  # (B, K)
        t0 = time.perf_counter()
        was_training = self.training
        self.eval()
        if self.action_interface not in ("decoder", "parsing"):
            raise ValueError(f"action_interface must be 'decoder' or 'parsing', got {self.action_interface!r}")
        use_decoder = self.action_interface == "decoder"
        if not write_answer and not use_decoder:
            raise ValueError("act_batch: write_answer=False needs the decoder interface (the parsing interface reads the answer)")
        exs = [self.processor.encode(o, i, h, granularity=granularity) for o, i, h in zip(observations, instructions, histories)]
        t1 = time.perf_counter()
        n = len(exs)
        texts: list[str] = [""] * n
        probs = torch.zeros(n, len(self.vocab.names))
        vel = torch.zeros(n, 3)
        timing_parts: dict[str, float] = {}
        t_dec = 0.0
        width = int(gen_kwargs.get("max_new_tokens") or self.cfg.model.max_new_tokens)
        rows_per_call = int(self.invariant_rows)
        if sample or rows_per_call <= 0:  # sampling shares one generator over the rows: one call
            chunks = [(None, list(range(n)))]
        else:
            chunks = invariant_chunks([len(e["input_ids"]) for e in exs], rows_per_call)
        for L, idx in chunks:
            rows = [exs[i] for i in idx]
            if L is not None:
                rows += [rows[-1]] * (rows_per_call - len(rows))
            batch = self.processor.collate(rows, padding_side="left", pad_to=L)
            g = self.generate(batch, sample=sample, stop_after_reasoning=not write_answer, **gen_kwargs)
            for k, v in g.timing_ms.items():
                timing_parts[k] = timing_parts.get(k, 0.0) + v
            td = time.perf_counter()
            if use_decoder:
                dec = self.decode_actions(g, width if L is not None else None)
                logits = dec.behavior_logits.float().cpu()  # (rows, K); the embodiment's behaviors only
                logits[: len(idx)] = logits[: len(idx)].masked_fill(~allowed[idx], float("-inf"))
                p_rows, v_rows = logits.softmax(-1), dec.velocity.float().cpu()
            t_dec += time.perf_counter() - td
            for j, i in enumerate(idx):
                texts[i] = g.texts[j]
                if use_decoder:
                    probs[i], vel[i] = p_rows[j], v_rows[j]
        t3 = time.perf_counter()
        timing = {"preprocess": (t1 - t0) * 1e3, **timing_parts, "decode": t_dec * 1e3, "total": (t3 - t0) * 1e3}
        outs = []
        for b, raw in enumerate(texts):
            reasoning, answer, ok = split_output(raw)
            if not write_answer:
                ok = raw.strip().startswith(THINK) and raw.strip().endswith(END_THINK)
            if use_decoder:
                k = int(probs[b].argmax())
                action = TaskAction(float(vel[b, 0]), float(vel[b, 1]), float(vel[b, 2]), self.vocab.name(k))
                bp = {n: float(probs[b, i]) for i, n in enumerate(self.vocab.names)}
            else:
                vocab = self.vocab if bool(allowed[b].all()) else BehaviorVocab(n for n, a in zip(self.vocab.names, allowed[b]) if a)
                action = parse_action(answer if ok else raw, vocab, self.cfg.model.nav_period_s).action
                bp = {}
            outs.append(PolicyOutput(reasoning=reasoning, answer=answer, action=action, raw=raw, behavior_probs=bp, timing_ms=dict(timing), well_formed=ok))
        self.train(was_training)
        return outs

    # ------------------------------------------------------------------ checkpoints
    def _external(self) -> dict[str, str]:
        """Frozen pretrained weights read from outside the checkpoint (not saved)."""
        m = self.cfg.model
        ext = {}
        if m.backbone != TINY and m.lora.enabled:
            ext["backbone"] = m.backbone
        if m.freeze_encoders:
            for mod in MODS:
                if getattr(self.encoders[mod], "pretrained", False):
                    ext[f"encoders.{mod}"] = getattr(m, f"{mod}_encoder_path") or m.backbone
        return ext

    def checkpoint_state_dict(self) -> dict[str, torch.Tensor]:
        """The tensors a checkpoint holds: all but external frozen pretrained weights."""
        ext = self._external()
        sd = self.state_dict()
        keep = {}
        for k, v in sd.items():
            if "backbone" in ext and k.startswith("lm.") and "lora_" not in k:
                continue
            if any(k.startswith(f"{e}.") for e in ext if e.startswith("encoders.")):
                continue
            keep[k] = v
        return keep

    def save_pretrained(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        from ..configuration import save_config

        tensors = self.checkpoint_state_dict()

        def extra(tmp: Path) -> None:
            self.tokenizer.save_pretrained(str(tmp))
            save_config(self.cfg, tmp / CONFIG)
            (tmp / "behaviors.json").write_text(json.dumps(self.vocab.to_list()), encoding="utf-8")

        n_all = sum(p.numel() for p in self.parameters())
        n_tr = sum(p.numel() for p in self.parameters() if p.requires_grad)
        meta = {
            "preset": self.cfg.preset,
            "param_counts": {"total": n_all, "trainable": n_tr, "saved": sum(v.numel() for v in tensors.values())},
            "external": self._external(),
            "dtype": self.cfg.model.torch_dtype,
            "action_interface": self.action_interface,
            "user": metadata or {},
        }
        return write_checkpoint(path, tensors, extra, meta)

    @classmethod
    def from_pretrained(cls, path: str | Path, map_location: str | torch.device = "cpu", expect_behaviors: Sequence[str] | None = None) -> "MobileVLAPolicy":
        """Load and validate a checkpoint; every mismatch is named in the error. The policy is
        rebuilt from the ``PolicyConfig`` in its config.yaml (``pol.cfg``): any preset it was
        saved with (``model.config.MODEL_PRESETS``), an unknown one is an error."""
        p = Path(path)
        meta = read_metadata(p)
        cfg = read_policy_config(p)
        behaviors = read_behaviors(p)
        if behaviors != list(cfg.behaviors):
            raise CheckpointError(f"{p}: behaviors.json {behaviors} does not match config.yaml behaviors {list(cfg.behaviors)}")
        if expect_behaviors is not None and list(expect_behaviors) != behaviors:
            raise CheckpointError(f"{p}: checkpoint behavior vocabulary {behaviors} differs from the expected {list(expect_behaviors)}")
        tok = load_tokenizer(p)
        pol = cls.build(cfg, tokenizer=tok)
        want = {k: v.shape for k, v in pol.checkpoint_state_dict().items()}
        loaded = load_tensors(p)
        probs = compare_tensors(want, loaded, f"{p}/model.safetensors")
        if probs:
            raise CheckpointError("checkpoint does not match its config:\n  " + "\n  ".join(probs))
        missing, unexpected = pol.load_state_dict(loaded, strict=False)
        assert not unexpected, unexpected
        pol.action_interface = meta.get("action_interface", cfg.model.action_interface)
        pol.to(map_location)
        pol.set_stage("inference")
        pol.eval()
        return pol


def split_output(raw: str) -> tuple[str, str, bool]:
    """(reasoning, answer, well_formed); lenient extraction when the output is malformed."""
    try:
        r, a = parse_output(raw)
        return r, a, True
    except FormatError:
        pass
    r = raw.split("<think>", 1)[1] if "<think>" in raw else ""
    r = r.split("</think>", 1)[0].strip()
    a = raw.split("<answer>", 1)[1] if "<answer>" in raw else ""
    a = a.split("</answer>", 1)[0].strip()
    return r, a, False
