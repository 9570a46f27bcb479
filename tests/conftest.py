"""Fixtures shared by several test files."""

import pytest


@pytest.fixture(scope="session")
def deploy_backend(tmp_path_factory):
    """The real tiny ``MobileVLAPolicy`` (random init) behind a server backend."""
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.testing import build_tiny_checkpoint

    ckpt = build_tiny_checkpoint(tmp_path_factory.mktemp("deploy") / "tiny")
    return MobileVLABackend.from_checkpoint(str(ckpt))


@pytest.fixture(scope="session")
def lockstep_ckpt(tmp_path_factory):
    """A tiny random-init checkpoint (32 px, 8 new tokens) for closed-loop evaluation tests."""
    import torch

    from mobilevla.config import load_config
    from mobilevla.experiments.presets import DEMO_MODEL
    from mobilevla.model import MobileVLAPolicy

    torch.manual_seed(0)
    cfg = load_config("tiny", overrides=[*DEMO_MODEL, "model.max_new_tokens=8", "model.image_size=32"])
    corpus = ["<think>the goal is not in view yet, so I walk on</think><answer>move forward 25 cm</answer>",
              "<think>I have reached the goal, so I stop.</think><answer>stop</answer>"] * 20
    return MobileVLAPolicy.build(cfg, corpus=corpus).save_pretrained(tmp_path_factory.mktemp("ck") / "final")


def overfit(pol, batch, steps: int, lr: float = 1e-2) -> None:
    """``steps`` AdamW steps of the full SFT loss (L_CoT + L_loc + L_beh) on one collated batch:
    the tests' way to make a small policy reproduce a record."""
    import torch

    opt = torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=lr)
    pol.train()
    for _ in range(steps):
        out = pol(batch)
        loss = out["loss_cot"] + out["loss_loc"] + out["loss_beh"]
        opt.zero_grad()
        loss.backward()
        opt.step()
