"""Reward-weighted SFT: the paper's "Reward-SFT" row (reward, no sampling; Appendix A).

One greedy output per input (``num_generations`` is forced to 1, ``sample=False``) is scored
with the GRPO rewards; the update minimises its reward-weighted token NLL
(``reward_sft_math``). No reference model and no KL term.
"""

from __future__ import annotations

from typing import Any


from .reward_sft_math import reward_weighted_nll, reward_weights
from .rollout import gather_completion


def reward_sft_update(model, rollout, batch, positions, gcfg, optimizer, acc, params) -> dict[str, Any]:
    mask = rollout.completion_mask
    w = reward_weights(rollout.rewards, gcfg.reward_sft_temperature)
    for _ in range(gcfg.epochs_per_batch):
        with acc.autocast():
            out = model(batch, run_decoder=False)
            logp = gather_completion(out["token_logprobs"], positions, mask)
            loss = reward_weighted_nll(logp, mask.to(logp.device), w.to(logp.device))
        optimizer.zero_grad(set_to_none=True)
        acc.backward(loss)
        if gcfg.max_grad_norm > 0:
            acc.clip_grad_norm_(params, gcfg.max_grad_norm)
        optimizer.step()
    return {"loss": float(loss.detach()), "weight_max": float(w.max()), "weight_min": float(w.min())}


__all__ = ["reward_sft_update"]
