"""Tokenizers: a byte-level BPE trained on the corpus (tiny preset) or a local HF tokenizer.

The tiny tokenizer knows the structured-output tags and the observation placeholders as
single special tokens. A pretrained tokenizer (LLaMA-3, NaVILA) keeps the tags as plain text
(several tokens each, so LoRA needs no new embedding rows); the placeholders are added as
special tokens whose embedding rows are never looked up (the processor splices projected
observation tokens into those slots).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

PAD, BOS, EOS, UNK = "<pad>", "<bos>", "<eos>", "<unk>"
THINK, END_THINK, ANSWER, END_ANSWER = "<think>", "</think>", "<answer>", "</answer>"
OBS_TOKENS = {"rgb": "<obs_rgb>", "depth": "<obs_depth>", "point": "<obs_point>"}
STRUCT_TAGS = (THINK, END_THINK, ANSWER, END_ANSWER)
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK, *STRUCT_TAGS, *OBS_TOKENS.values())


def default_corpus() -> list[str]:
    """A small seed corpus (numbers, the answer grammars, common words) so that a tokenizer
    exists before any data does. Real corpora are appended to it by ``train_tokenizer``."""
    from ..types import DEFAULT_BEHAVIORS

    words = (
        "the a an to of and in on at for with from forward left right turn move stop go walk "
        "chair table door room kitchen bedroom hallway sofa bed shelf cabinet box ball tray bar "
        "gate obstacle target goal path clear ahead behind near far slowly quickly approach avoid "
        "through under crawl unload reach grasp lift transport place stand sit instruction history "
        "step nav episode mode velocity behavior degrees cm metres meters is are I should then now"
    ).split()
    lines = [" ".join(words[i : i + 12]) for i in range(0, len(words), 12)]
    for v in range(-20, 21):
        lines.append(f'{{"velocity":[{v / 10:.1f},0.0,{-v / 20:.2f}],"behavior":"locomotion"}}')
    for b in DEFAULT_BEHAVIORS:
        lines.append(f'{{"velocity":[0.0,0.0,0.0],"behavior":"{b}"}}')
    for n in (25, 50, 75, 100, 125, 150, 200):
        lines.append(f"move forward {n} cm")
    for d in (15, 30, 45, 60, 90, 180):
        lines += [f"turn left {d} degrees", f"turn right {d} degrees"]
    lines.append("stop")
    return lines


def train_tokenizer(corpus: Iterable[str] | None = None, vocab_size: int = 2048, min_frequency: int = 2):
    """Train a byte-level BPE with ``tokenizers`` on ``corpus`` (plus the seed corpus).

    Returns a ``transformers.PreTrainedTokenizerFast`` with pad/bos/eos/unk set and the tags
    and observation placeholders as single special tokens.
    """
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
    from transformers import PreTrainedTokenizerFast

    def lines() -> Iterator[str]:
        yield from default_corpus()
        if corpus is not None:
            for t in corpus:
                # split tags off so BPE does not learn merges across them
                for tag in STRUCT_TAGS:
                    t = t.replace(tag, " ")
                yield t

    tok = Tokenizer(models.BPE(unk_token=UNK))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        min_frequency=min_frequency,
        special_tokens=list(SPECIAL_TOKENS),
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(lines(), trainer=trainer)
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token=PAD, bos_token=BOS, eos_token=EOS, unk_token=UNK,
        additional_special_tokens=[*STRUCT_TAGS, *OBS_TOKENS.values()],
    )
    return fast


def prepare_pretrained_tokenizer(tok):
    """Make a pretrained tokenizer usable: a pad token, and the observation placeholders."""
    missing = [t for t in OBS_TOKENS.values() if t not in tok.get_vocab()]
    if missing:
        tok.add_special_tokens({"additional_special_tokens": missing}, replace_extra_special_tokens=False)
    if tok.pad_token is None:
        tok.pad_token = tok.eos_token
    return tok


def load_tokenizer(path: str | os.PathLike):
    """Load a tokenizer directory (``tokenizer.json`` + config) from local files only."""
    from transformers import AutoTokenizer

    p = Path(path)
    if not (p / "tokenizer.json").exists() and not (p / "tokenizer_config.json").exists():
        raise FileNotFoundError(f"no tokenizer in {p} (expected tokenizer.json or tokenizer_config.json)")
    tok = AutoTokenizer.from_pretrained(str(p), local_files_only=True)
    return prepare_pretrained_tokenizer(tok)


class GoalClaimIds(NamedTuple):
    """The token ids of the template rationale's goal claim ("The goal is in view" / "The goal is
    not in view", ``data.template_teacher``), decided by the token after " goal", " is"."""

    goal: int
    is_: int
    yes: int  # " in"
    no: int  # " not"


def goal_claim_token_ids(tok) -> GoalClaimIds:
    """The ids of " goal", " is", " in" and " not". ``ValueError`` when the tokenizer splits one of
    them (a pretrained one may)."""
    ids = []
    for w in (" goal", " is", " in", " not"):
        t = list(tok(w, add_special_tokens=False).input_ids)
        if len(t) != 1:
            raise ValueError(f"the goal claim needs {w!r} as one token; this tokenizer splits it into {len(t)}")
        ids.append(int(t[0]))
    return GoalClaimIds(*ids)


def single_token_id(tok, text: str) -> int | None:
    """The id of ``text`` when the tokenizer has it as one token, else None."""
    tid = tok.convert_tokens_to_ids(text)
    if tid is None or tid == tok.unk_token_id and text != tok.unk_token:
        return None
    return int(tid)
