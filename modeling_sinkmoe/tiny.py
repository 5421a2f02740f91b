"""Tiny random-init checkpoints built offline: SinkMoe by default, and GptOss / Qwen3 / Llama for "swap in another
checkpoint" tests. Nothing here downloads anything.

The tokenizer is a byte-level BPE trained on text that installed packages ship (tau2's domain policies and tool
sources), with TRL's Qwen2.5 chat template by default (or another family's TRL template, its special tokens added),
so TRL recognizes it for tool-call parsing. The same call writes the same files byte for byte. Usage:
`python -m modeling_sinkmoe.tiny OUT_DIR [--arch sinkmoe|gpt_oss|qwen3|llama] [--size tiny|small] [--template ...]`.
"""

import argparse
import importlib.resources
from pathlib import Path

import torch
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors, trainers
from transformers import (
    AutoModelForCausalLM,
    GenerationConfig,
    GptOssConfig,
    LlamaConfig,
    PreTrainedTokenizerFast,
    Qwen3Config,
)

from .configuration_sinkmoe import SinkMoeConfig

SPECIAL_TOKENS = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
# Qwen2.5 keeps the tool tags as added (non-special) tokens so they survive `skip_special_tokens` decoding.
TOOL_TOKENS = ["<tool_call>", "</tool_call>", "<tool_response>", "</tool_response>"]
VOCAB_SIZE = 1024
SEED = 0
# SinkMoe sizes. "small" is the warm-start policy of the CPU learning recipe: twice the width (the tiny one cannot
# memorize six retail expert episodes well enough to solve them when sampled), the same attention width and layers,
# so a retail-length forward costs about the same (attention over 7-9K tokens dominates it).
SIZES = {"tiny": {}, "small": {"hidden_size": 128, "intermediate_size": 128}}
# Chat-template families, as the real checkpoints ship them: TRL's template file, the special tokens it emits, and
# the tokens that end an assistant turn (the generation config's eos ids; the first is the tokenizer's eos).
TEMPLATES = {
    "qwen2_5": ("qwen2_5.jinja", [], ["<|im_end|>"]),
    "qwen3": ("qwen3.jinja", [], ["<|im_end|>"]),
    "gpt_oss": ("gptoss.jinja", ["<|start|>", "<|end|>", "<|return|>", "<|call|>", "<|message|>", "<|channel|>",
                                 "<|constrain|>"], ["<|return|>", "<|call|>"]),
    "llama3_1": ("llama3_1.jinja", ["<|begin_of_text|>", "<|start_header_id|>", "<|end_header_id|>", "<|eot_id|>",
                                    "<|eom_id|>", "<|python_tag|>"], ["<|eot_id|>", "<|eom_id|>"]),
}


def _corpus() -> list[str]:
    """Text the tokenizer learns from: what installed packages ship, read in a fixed order."""
    tau2 = importlib.resources.files("tau2")
    files = [
        tau2 / "data/tau2/domains/retail/policy.md",
        tau2 / "data/tau2/domains/airline/policy.md",
        tau2 / "domains/retail/tools.py",
        tau2 / "domains/airline/tools.py",
    ]
    return [f.read_text(encoding="utf-8") for f in files] + [chat_template()]


def chat_template(family: str = "qwen2_5") -> str:
    """TRL's template of `family`, verbatim: `trl.chat_template_utils.add_response_schema` matches it by equality."""
    return (importlib.resources.files("trl") / "chat_templates" / TEMPLATES[family][0]).read_text(encoding="utf-8")


def use_template(tokenizer: PreTrainedTokenizerFast, family: str) -> list[int]:
    """Give `tokenizer` the chat template of `family` and its special tokens; return the end-of-turn ids."""
    if family not in TEMPLATES:
        raise ValueError(f"unknown template {family!r}; choose one of {', '.join(TEMPLATES)}")
    _, specials, ends = TEMPLATES[family]
    if specials:
        tokenizer.add_special_tokens({"additional_special_tokens": specials})
    tokenizer.chat_template = chat_template(family)
    tokenizer.eos_token = ends[0]
    if family == "llama3_1":  # the template opens every conversation with it
        tokenizer.bos_token = "<|begin_of_text|>"
    return tokenizer.convert_tokens_to_ids(ends)


def build_tokenizer(vocab_size: int = VOCAB_SIZE) -> PreTrainedTokenizerFast:
    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.ByteLevel(trim_offsets=False)
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size - len(TOOL_TOKENS),
        special_tokens=SPECIAL_TOKENS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(_corpus(), trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok,
        eos_token="<|im_end|>",
        pad_token="<|endoftext|>",
        additional_special_tokens=["<|im_start|>"],
        model_max_length=32768,
        padding_side="left",
    )
    fast.add_tokens(TOOL_TOKENS)
    fast.chat_template = chat_template()
    return fast


def tiny_config(arch: str, tokenizer: PreTrainedTokenizerFast, **overrides):
    """A few-hundred-thousand-parameter config of `arch` sized to `tokenizer`; `overrides` replace any field."""
    ids = {
        "vocab_size": len(tokenizer),
        "pad_token_id": tokenizer.pad_token_id,
        "eos_token_id": tokenizer.eos_token_id,
        "bos_token_id": None,
    }
    shape = {"hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2, "num_attention_heads": 4,
             "num_key_value_heads": 2, "head_dim": 16, "max_position_embeddings": 32768}
    moe = {"num_local_experts": 4, "num_experts_per_tok": 2, "sliding_window": 64,
           "layer_types": ["sliding_attention", "full_attention"]}
    if arch == "sinkmoe":
        return SinkMoeConfig(**{**ids, **shape, **moe, "intermediate_size": 64, **overrides})
    if arch == "gpt_oss":
        # YaRN x32 over 4096 positions, as gpt-oss ships it.
        return GptOssConfig(**{**ids, **shape, **moe, "intermediate_size": 64, "max_position_embeddings": 131072,
                               **overrides})
    if arch == "qwen3":
        return Qwen3Config(**{**ids, **shape, "tie_word_embeddings": False, **overrides})
    if arch == "llama":
        return LlamaConfig(**{**ids, **shape, **overrides})
    raise ValueError(f"unknown arch {arch!r}; choose one of sinkmoe, gpt_oss, qwen3, llama")


def build_tiny_checkpoint(out_dir: str | Path, arch: str = "sinkmoe", seed: int = SEED, size: str = "tiny",
                          template: str = "qwen2_5", **config_overrides) -> Path:
    """Write a random-init `arch` checkpoint (of a SinkMoe `size`) plus tokenizer with the chat template of `template`
    to `out_dir` and return the path."""
    if size not in SIZES or (size != "tiny" and arch != "sinkmoe"):
        raise ValueError(f"unknown size {size!r} for {arch}; SinkMoe sizes: {', '.join(SIZES)} (other archs: tiny)")
    out_dir = Path(out_dir)
    tokenizer = build_tokenizer()
    ends = use_template(tokenizer, template)
    config = tiny_config(arch, tokenizer, **{**SIZES[size], **config_overrides})
    torch.manual_seed(seed)
    model = AutoModelForCausalLM.from_config(config, dtype=torch.float32)
    model.generation_config = GenerationConfig(
        eos_token_id=ends if len(ends) > 1 else ends[0], pad_token_id=tokenizer.pad_token_id, do_sample=True,
        max_new_tokens=64,
    )
    model.save_pretrained(out_dir)
    tokenizer.save_pretrained(out_dir)
    return out_dir


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out_dir")
    parser.add_argument("--arch", default="sinkmoe", choices=["sinkmoe", "gpt_oss", "qwen3", "llama"])
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--size", default="tiny", choices=list(SIZES), help="SinkMoe size")
    parser.add_argument("--template", default="qwen2_5", choices=list(TEMPLATES), help="chat-template family")
    args = parser.parse_args(argv)
    path = build_tiny_checkpoint(args.out_dir, args.arch, args.seed, args.size, args.template)
    n_params = sum(p.numel() for p in AutoModelForCausalLM.from_pretrained(path).parameters())
    size = sum(f.stat().st_size for f in path.iterdir())
    print(f"wrote a {args.arch} tiny checkpoint to {path}: {n_params:,} parameters, {size / 1e6:.2f} MB on disk")


if __name__ == "__main__":
    main()
