"""The offline tiny checkpoints: reproducible bytes, a working tokenizer and chat template, other architectures."""

import hashlib

import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer
from trl.chat_template_utils import add_response_schema, parse_response

from modeling_sinkmoe.loading import load_model_and_tokenizer
from modeling_sinkmoe.tiny import build_tiny_checkpoint, main

TOOLS = [{"type": "function", "function": {
    "name": "find_user_id_by_email", "description": "Find a user id by email.",
    "parameters": {"type": "object", "properties": {"email": {"type": "string"}}, "required": ["email"]}}}]
CONVERSATION = [
    {"role": "system", "content": "You are a retail agent."},
    {"role": "user", "content": "Hi, I want to return an item."},
    {"role": "assistant", "content": "", "tool_calls": [{"id": "c1", "type": "function", "function": {
        "name": "find_user_id_by_email", "arguments": {"email": "ann@example.com"}}}]},
    {"role": "tool", "tool_call_id": "c1", "content": "ann_9871"},
    {"role": "assistant", "content": "Thanks Ann, which order?"},
    {"role": "user", "content": "#W2378156"},
]


def digests(folder):
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(folder.iterdir())}


def test_build_is_byte_for_byte_reproducible(tiny_checkpoint, tmp_path):
    first = tiny_checkpoint("sinkmoe")
    again = build_tiny_checkpoint(tmp_path / "again")
    assert digests(first) == digests(again)
    assert {"model.safetensors", "config.json", "tokenizer.json", "chat_template.jinja"} <= set(digests(first))


def test_tokenizer_round_trips_text(tiny_checkpoint):
    tok = AutoTokenizer.from_pretrained(tiny_checkpoint())
    for text in ["Order #W2378156 for ann@example.com: $1,234.50", "naïve café 🙂\n\ttabs", ""]:
        assert tok.decode(tok(text)["input_ids"]) == text
    # Trained on the retail policy, common domain words take few tokens; bytes alone would take one each.
    assert len(tok("exchange delivered order")["input_ids"]) <= 6


def test_chat_template_renders_tools_and_parses_tool_calls(tiny_checkpoint):
    tok = add_response_schema(AutoTokenizer.from_pretrained(tiny_checkpoint()))
    text = tok.apply_chat_template(CONVERSATION, tools=TOOLS, tokenize=False, add_generation_prompt=True)
    assert text.index('"description": "Find a user id by email."') < text.index("<|im_start|>user")  # the schema
    assert '<tool_call>\n{"name": "find_user_id_by_email", "arguments": {"email": "ann@example.com"}}' in text
    assert "<tool_response>\nann_9871\n</tool_response>" in text
    assert text.count("<|im_start|>assistant") == 3 and text.endswith("<|im_start|>assistant\n")
    prefix = tok.apply_chat_template(CONVERSATION, tools=TOOLS, add_generation_prompt=True, return_dict=False)
    reply = '<tool_call>\n{"name": "find_user_id_by_email", "arguments": {"email": "x@y.z"}}\n</tool_call><|im_end|>'
    parsed = parse_response(tok, tok(reply)["input_ids"], prefix=prefix)
    assert parsed["tool_calls"][0]["function"] == {"name": "find_user_id_by_email", "arguments": {"email": "x@y.z"}}


@pytest.mark.parametrize("arch", ["gpt_oss", "qwen3", "llama"])
def test_other_architectures_load_and_generate(tiny_checkpoint, arch):
    model, tok = load_model_and_tokenizer(tiny_checkpoint(arch), attn_implementation="eager")
    assert model.config.model_type == arch and model.config.vocab_size == len(tok)
    ids = tok.apply_chat_template(CONVERSATION, add_generation_prompt=True, return_tensors="pt", return_dict=True)
    out = model.generate(**ids, max_new_tokens=4, do_sample=False)
    assert out.shape[1] == ids["input_ids"].shape[1] + 4


def test_missing_tokenizer_is_a_clear_oserror(tiny_checkpoint, tmp_path):
    AutoModelForCausalLM.from_pretrained(tiny_checkpoint()).save_pretrained(tmp_path)
    with pytest.raises(OSError, match="holds no tokenizer"):
        load_model_and_tokenizer(tmp_path)


def test_cli_writes_a_loadable_checkpoint(tmp_path, capsys):
    main([str(tmp_path / "ckpt")])
    assert "parameters" in capsys.readouterr().out
    model = AutoModelForCausalLM.from_pretrained(tmp_path / "ckpt")
    assert model.config.model_type == "sinkmoe"
    assert torch.isfinite(model(torch.tensor([[1, 2, 3]])).logits).all()


def test_trl_builds_a_reference_model_from_the_checkpoint(tiny_checkpoint):
    # TRL builds the reference model (beta > 0) from the path; it must resolve an architecture outside transformers.
    from trl.trainer.utils import create_model_from_path

    model = create_model_from_path(str(tiny_checkpoint()))
    assert type(model).__name__ == "SinkMoeForCausalLM"
