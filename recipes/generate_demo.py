"""Smoke demo: build the tiny SinkMoe checkpoint offline, load it through the Auto classes and generate a reply.

It shows the model side only (no training); the main job is `recipes/grpo_retail.py`.
"""

import argparse
import os
import tempfile

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

import modeling_sinkmoe  # noqa: E402, F401  (registers the model type and the sink_flex backend)
from modeling_sinkmoe.loading import load_model_and_tokenizer  # noqa: E402
from modeling_sinkmoe.tiny import build_tiny_checkpoint  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model_name_or_path", help="checkpoint to load; default: build the tiny one")
    parser.add_argument("--attn_implementation", default="sink_flex", help="eager, sink_flex, flex_attention, ...")
    parser.add_argument("--max_new_tokens", type=int, default=24)
    args = parser.parse_args()
    attn = args.attn_implementation
    path = args.model_name_or_path or build_tiny_checkpoint(tempfile.mkdtemp(prefix="sinkmoe-tiny-"))
    model, tokenizer = load_model_and_tokenizer(path, attn_implementation=attn)
    messages = [{"role": "system", "content": "You are a retail customer-service agent."},
                {"role": "user", "content": "Hi, I'd like to return the shoes from order #W2378156."}]
    inputs = tokenizer.apply_chat_template(messages, add_generation_prompt=True, return_tensors="pt", return_dict=True)
    torch.manual_seed(0)
    out = model.generate(**inputs, max_new_tokens=args.max_new_tokens, do_sample=True)
    reply = tokenizer.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"{model.config.model_type} ({n_params:,} parameters, attn_implementation={attn}) replied: {reply!r}")


if __name__ == "__main__":
    main()
