"""A lean inference path for Llama-architecture backbones (the tiny preset on a CPU).

Same weights and the same math as ``LlamaModel`` (RMSNorm, rotary embeddings from the model's
own ``rotary_emb``, grouped-query SDPA attention, SwiGLU MLP), but with a preallocated static
KV cache and none of the per-call mask/cache bookkeeping, which dominates the per-token cost
of a small model. Used only when the backbone is a plain ``LlamaForCausalLM`` (no peft
adapters, no rope variants it cannot express); ``tests/test_model_generation.py`` checks it
against the Hugging Face forward.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def supports_fast_path(base) -> bool:
    cfg = getattr(base, "config", None)
    if cfg is None or getattr(cfg, "model_type", None) != "llama":
        return False
    if any("lora_" in n for n, _ in base.named_parameters()):
        return False
    if sum(p.numel() for p in base.parameters()) > 300_000_000:
        return False  # large models: the HF path (its fused kernels, no duplicated fused weights)
    if getattr(cfg, "attention_bias", False) or getattr(cfg, "mlp_bias", False) or getattr(cfg, "hidden_act", "silu") != "silu":
        return False
    return True


class FastLlama:
    """Prefill + one-token steps over a static cache. Inputs are left-padded."""

    def __init__(self, base, batch: int, max_len: int, dtype: torch.dtype, device):
        m = base.model
        c = base.config
        self.layers = m.layers
        self.norm = m.norm
        self.embed = m.embed_tokens
        self.nh = c.num_attention_heads
        self.nkv = c.num_key_value_heads
        self.hd = getattr(c, "head_dim", None) or c.hidden_size // self.nh
        self.eps = c.rms_norm_eps
        self.scale = self.hd**-0.5
        L = len(self.layers)
        self.k = torch.zeros(L, batch, self.nkv, max_len, self.hd, dtype=dtype, device=device)
        self.v = torch.zeros_like(self.k)
        pos = torch.arange(max_len, device=device)[None]
        dummy = torch.zeros(1, 1, self.hd, dtype=dtype, device=device)
        cos, sin = m.rotary_emb(dummy, pos)  # (1, max_len, hd)
        half = self.hd // 2
        sign = torch.cat([-torch.ones(half), torch.ones(self.hd - half)]).to(device=device, dtype=dtype)
        self.cos, self.sin = cos[0].to(dtype), sin[0].to(dtype) * sign  # (max_len, hd); sin carries rotate_half's sign
        self.perm = torch.cat([torch.arange(half, self.hd), torch.arange(0, half)]).to(device)
        self.len = 0
        self.all_ok = True
        self.w = _fused_weights(base, self.nh * self.hd, self.scale)
        self.key_ok = torch.zeros(batch, max_len, dtype=torch.bool, device=device)  # valid cache slots

    @staticmethod
    def _rms(x, w, eps):
        if x.dtype == torch.float32:
            return F.rms_norm(x, (x.shape[-1],), w, eps)  # one kernel; same math in fp32
        xf = x.float()
        return w * (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + eps)).to(x.dtype)

    def _rot(self, x, cos, sin):  # x (B, h, T, hd); cos (B, 1, T, hd)
        # x * cos + rotate_half(x) * sin, with rotate_half(x) = x[..., perm] * sign
        return torch.addcmul(x * cos, x.index_select(-1, self.perm), sin)

    def _attend(self, q, k, v, mask):
        """Plain masked attention with grouped KV heads (faster than CPU SDPA on strided
        cache views). q (B, nh, T, hd), k/v (B, nkv, e, hd), mask (B, 1, T|1, e) bool."""
        B, nh, T, hd = q.shape
        g = nh // self.nkv
        qg = q.view(B, self.nkv, g * T, hd)
        att = torch.matmul(qg, k.transpose(-1, -2))  # (B, nkv, g*T, e); q is pre-scaled

        if mask is not None:
            att = att.view(B, self.nkv, g, T, -1).masked_fill(~mask[:, :, None], float("-inf")).view(B, self.nkv, g * T, -1)
        att = att.softmax(-1)
        return torch.matmul(att, v).view(B, nh, T, hd)

    def _run(self, x: torch.Tensor, pos: torch.Tensor, new_ok: torch.Tensor) -> torch.Tensor:
        """x (B, T, d) at positions pos (B, T); new_ok (B, T) valid new tokens -> (B, T, d)."""
        B, T, _ = x.shape
        s, e = self.len, self.len + T
        self.key_ok[:, s:e] = new_ok
        cos, sin = self.cos[pos][:, None], self.sin[pos][:, None]  # (B, 1, T, hd)
        keys_ok = self.key_ok[:, :e]  # (B, e)
        if T == 1:
            mask = None if self.all_ok else keys_ok[:, None, None, :]  # (B, 1, 1, e)
        else:
            self.all_ok = bool(new_ok.all())
            causal = torch.ones(T, e, dtype=torch.bool, device=x.device).tril(s)  # (T, e)
            mask = causal[None, None] & keys_ok[:, None, None, :]  # (B, 1, T, e)
            # a padding query row would see nothing: let it see itself to avoid NaN
            eye = torch.zeros(T, e, dtype=torch.bool, device=x.device)
            eye[torch.arange(T), s + torch.arange(T)] = True
            mask = mask | eye[None, None]
        nq, nk = self.nh * self.hd, self.nkv * self.hd
        for i, lyr in enumerate(self.layers):
            w_qkv, w_o, w_gu, w_down, n1, n2 = self.w[i]
            h = self._rms(x, n1, self.eps)
            qkv = F.linear(h, w_qkv)  # (B, T, nq + 2 nk)
            qk = self._rot(qkv[..., : nq + nk].view(B, T, self.nh + self.nkv, self.hd).transpose(1, 2), cos, sin)
            q, k = qk[:, : self.nh], qk[:, self.nh :]  # (B, nh, T, hd), (B, nkv, T, hd)
            v = qkv[..., nq + nk :].view(B, T, self.nkv, self.hd).transpose(1, 2)
            self.k[i, :, :, s:e], self.v[i, :, :, s:e] = k, v
            o = self._attend(q, self.k[i, :, :, :e], self.v[i, :, :, :e], mask)  # (B, nh, T, hd)
            x = torch.addmm(x.view(B * T, -1), o.transpose(1, 2).reshape(B * T, -1), w_o.t()).view(B, T, -1)
            h = self._rms(x, n2, self.eps)
            gate, up = F.linear(h, w_gu).chunk(2, -1)
            x = torch.addmm(x.view(B * T, -1), (F.silu(gate) * up).view(B * T, -1), w_down.t()).view(B, T, -1)
        self.len = e
        return self._rms(x, self.norm.weight, self.eps)

    def prefill(self, embeds: torch.Tensor, attention_mask: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        return self._run(embeds, pos, attention_mask.bool())

    def step(self, ids: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """ids (B,), pos (B,) -> (B, 1, d)."""
        x = F.embedding(ids[:, None], self.embed.weight)
        return self._run(x, pos[:, None], torch.ones(ids.shape[0], 1, dtype=torch.bool, device=ids.device))


def _fused_weights(base, nq: int, scale: float) -> list[tuple[torch.Tensor, ...]]:
    """Per layer (W_qkv with the q rows pre-scaled by 1/sqrt(head_dim), W_o, W_gate_up, W_down,
    norm1, norm2), cached on the module and rebuilt whenever any weight changed in place
    (``Tensor._version``) or was replaced."""
    layers = base.model.layers
    params = [p for lyr in layers for p in lyr.parameters()]
    key = tuple((p.data_ptr(), p._version) for p in params)
    cached = getattr(base, "_mobilevla_fused", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    with torch.no_grad():
        w = []
        for lyr in layers:
            a, m = lyr.self_attn, lyr.mlp
            w.append((
                torch.cat([a.q_proj.weight * scale, a.k_proj.weight, a.v_proj.weight], 0),
                a.o_proj.weight,
                torch.cat([m.gate_proj.weight, m.up_proj.weight], 0),
                m.down_proj.weight,
                lyr.input_layernorm.weight,
                lyr.post_attention_layernorm.weight,
            ))
    object.__setattr__(base, "_mobilevla_fused", (key, w))
    return w
