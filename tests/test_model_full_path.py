"""The full preset's code path (NaVILA layout, SigLIP, Depth Anything V2, LoRA r16/alpha32)
on tiny random-init models of the same classes, loaded from local files only."""

import json

import numpy as np
import pytest
import torch

from mobilevla.config import load_config
from mobilevla.model import MobileVLAPolicy
from mobilevla.types import Observation


def _tokenizer():
    """A byte-level BPE *without* the structured-output tags, like a pretrained LLaMA one."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tr = trainers.BpeTrainer(vocab_size=400, special_tokens=["<|begin_of_text|>", "<|end_of_text|>"], initial_alphabet=pre_tokenizers.ByteLevel.alphabet(), show_progress=False)
    tok.train_from_iterator(["<think>go to the chair</think><answer>move forward 50 cm</answer>"] * 5, tr)
    return PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<|begin_of_text|>", eos_token="<|end_of_text|>")


@pytest.fixture(scope="module")
def navila_dir(tmp_path_factory):
    from safetensors.torch import save_file
    from transformers import (DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config, LlamaConfig,
                              LlamaForCausalLM, SiglipVisionConfig, SiglipVisionModel)

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("navila")
    tok = _tokenizer()
    lm = LlamaForCausalLM(LlamaConfig(vocab_size=len(tok), hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                                      num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=512,
                                      bos_token_id=tok.bos_token_id, eos_token_id=tok.eos_token_id))
    lm.save_pretrained(root / "model" / "llm")
    tok.save_pretrained(root / "model" / "llm")
    sig = SiglipVisionModel(SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, image_size=56, patch_size=14))
    sig.save_pretrained(root / "model" / "vision_tower")
    # NaVILA's mlp_downsample projector: LayerNorm(4c), Linear(4c, d), GELU, Linear(d, d)
    proj = {"layers.1.weight": torch.rand(128), "layers.1.bias": torch.rand(128), "layers.2.weight": torch.randn(64, 128) * 0.05,
            "layers.2.bias": torch.zeros(64), "layers.4.weight": torch.randn(64, 64) * 0.05, "layers.4.bias": torch.zeros(64)}
    (root / "model" / "mm_projector").mkdir()
    save_file(proj, str(root / "model" / "mm_projector" / "model.safetensors"))
    bc = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2, image_size=56, patch_size=14,
                      out_features=["stage1", "stage2"], reshape_hidden_states=False)
    da = DepthAnythingForDepthEstimation(DepthAnythingConfig(backbone_config=bc, reassemble_hidden_size=32, neck_hidden_sizes=[16, 32],
                                                             fusion_hidden_size=16, head_hidden_size=8, reassemble_factors=[2, 1]))
    da.save_pretrained(root / "depth")
    return root, proj


@pytest.fixture(scope="module")
def policy(navila_dir):
    root, _ = navila_dir
    cfg = load_config("navila-8b", overrides=[
        f"model.backbone={root / 'model'}", f"model.depth_encoder_path={root / 'depth'}",
        "model.hidden_size=64", "model.num_layers=2", "model.num_heads=4", "model.num_kv_heads=2", "model.intermediate_size=128",
        "model.vocab_size=400", "model.max_seq_len=512", "model.rgb_frames=2", "model.rgb_tokens=4", "model.depth_tokens=4",
        "model.point_tokens=4", "model.image_size=56", "model.num_points=128", "model.torch_dtype=float32", "model.max_new_tokens=10",
    ])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield MobileVLAPolicy.build(cfg)
    torch.set_num_threads(threads)


def _obs():
    r = np.random.default_rng(0)
    return Observation(rgb=r.integers(0, 255, (2, 56, 56, 3), dtype=np.uint8), depth=r.random((2, 56, 56)).astype(np.float32),
                       points=r.normal(size=(300, 3)).astype(np.float32))


def test_loads_navila_layout_with_real_classes(policy, navila_dir):
    from peft import PeftModel
    from transformers import SiglipVisionModel

    _, proj = navila_dir
    assert isinstance(policy.lm, PeftModel)
    assert isinstance(policy.encoders["rgb"].model, SiglipVisionModel)
    assert type(policy.encoders["depth"].backbone).__name__ == "Dinov2Backbone"
    assert type(policy.encoders["point"]).__name__ == "PointGroupEncoder"  # built-in point transformer
    for k, v in proj.items():  # mm_projector weights were loaded
        assert torch.equal(policy.projectors["rgb"].proj.state_dict()[k], v)
    lcfg = policy.lm.peft_config["default"]
    assert lcfg.r == 16 and lcfg.lora_alpha == 32
    assert set(lcfg.target_modules) == {"q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"}
    # tags are plain text in a pretrained tokenizer: several tokens each
    assert policy.stop.single is None and policy.stop.think is None


def test_trainable_parameters_are_lora_projectors_and_decoder(policy):
    policy.set_stage("action_sft")
    names = policy.trainable_parameter_names()
    assert names and all("lora_" in n or n.split(".")[0] in {"projectors", "type_embed", "frame_embed", "decoder"} or n.startswith("encoders.point") for n in names)
    assert any("lora_" in n and "down_proj" in n for n in names)
    # frozen pretrained encoders; the built-in point transformer (random init) trains
    assert not any(n.startswith(("encoders.rgb", "encoders.depth")) for n in names)
    assert any(n.startswith("encoders.point") for n in names)
    policy.set_stage("grpo")
    assert not any(n.startswith("decoder.") for n in policy.trainable_parameter_names())
    policy.set_stage("action_sft")


def test_train_step_and_act(policy):
    p = policy.processor
    target = "<think>go to the chair</think><answer>move forward 50 cm</answer>"
    from mobilevla.types import TaskAction

    ex = p.encode(_obs(), "go to the chair", target=target, action=TaskAction(0.5, 0, 0))
    batch = p.collate([ex, ex])
    # the reasoning mask finds multi-token tags through the offsets
    assert policy.tokenizer.decode(batch["input_ids"][0][batch["reasoning_mask"][0]].tolist()) == "go to the chair"
    out = policy(batch)
    (out["loss_cot"] + out["loss_loc"] + out["loss_beh"]).backward()
    assert all(p.grad is not None for n, p in policy.named_parameters() if "lora_B" in n)
    assert all(p.grad is None for p in policy.encoders["rgb"].parameters())
    assert all(p.grad is None for p in policy.encoders["depth"].parameters())
    policy.zero_grad(set_to_none=True)
    o = policy.act(_obs(), "go to the chair")
    assert np.isfinite(o.action.velocity).all() and o.action.behavior in policy.vocab
    assert len(o.behavior_probs) == len(policy.vocab)
    g = policy.generate(p.collate([p.encode(_obs(), "go")] * 2, padding_side="left"), max_new_tokens=6)
    assert g.hidden.shape == (2, g.sequences.shape[1], 64) and g.obs_hidden.shape == (2, 2 * 4 + 4 + 4, 64)


def test_checkpoint_keeps_base_weights_external(policy, tmp_path):
    path = policy.save_pretrained(tmp_path / "ck")
    meta = json.loads((path / "metadata.json").read_text())
    assert set(meta["external"]) == {"backbone", "encoders.rgb", "encoders.depth"}
    from safetensors.torch import load_file

    names = set(load_file(str(path / "model.safetensors")))
    assert any("lora_A" in n for n in names)
    assert not any(n.startswith("lm.") and "lora_" not in n for n in names)
    assert not any(n.startswith(("encoders.rgb", "encoders.depth")) for n in names)
    assert any(n.startswith("encoders.point") for n in names)  # built-in, trained from scratch: saved
    loaded = MobileVLAPolicy.from_pretrained(path)
    a, b = policy.state_dict(), loaded.state_dict()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert loaded.act(_obs(), "go").raw == policy.act(_obs(), "go").raw
