"""Swapping in another checkpoint, as a user of each claimed architecture would: a few-layer random-init checkpoint
of SinkMoe, GptOss, Qwen3, Llama and SmolLM2 (its real config and tokenizer), each saved with its family's chat
template, through one GRPO step and one evaluation episode of the recipes; a template that cannot carry tool calls
stops at start with one error line unless plain-text actions are asked for."""

import json

import pytest
import test_recipes
import torch
from test_recipes import FAST, fails_with
from transformers import AutoConfig, AutoModelForCausalLM, AutoTokenizer, GenerationConfig

eval_retail, grpo_retail = test_recipes.eval_retail, test_recipes.grpo_retail

# arch: (tiny architecture, chat-template family as the real checkpoints ship it)
ARCHS = {"sinkmoe": ("sinkmoe", "qwen2_5"), "gpt_oss": ("gpt_oss", "gpt_oss"), "qwen3": ("qwen3", "qwen3"),
         "llama": ("llama", "llama3_1")}
# One mock-domain evaluation episode of one short turn.
EVAL = ["--domain", "mock", "--split", "base", "--env_id", "SinkFlex/Tau2Mock-v0", "--num_tasks", "1",
        "--num_trials", "1", "--max_turns", "1", "--max_new_tokens_per_turn", "8", "--use_cpu", "true"]
PLAIN_TEMPLATE = ("{% for m in messages %}{{ m['role'] }}: {{ m['content'] }}<|im_end|>\n{% endfor %}"
                  "{% if add_generation_prompt %}assistant: {% endif %}")


@pytest.fixture(scope="module")
def smollm2_small(smollm2_checkpoint, tmp_path_factory):
    """SmolLM2-135M-Instruct's config cut to 2 layers, random init, with its real tokenizer and generation config."""
    config = AutoConfig.from_pretrained(smollm2_checkpoint)
    config.num_hidden_layers = 2
    torch.manual_seed(0)
    model = AutoModelForCausalLM.from_config(config, dtype=torch.float32)
    model.generation_config = GenerationConfig.from_pretrained(smollm2_checkpoint)
    out = tmp_path_factory.mktemp("smollm2_small")
    model.save_pretrained(out)
    AutoTokenizer.from_pretrained(smollm2_checkpoint).save_pretrained(out)
    return out


def _checkpoint(name, tiny_checkpoint, request):
    if name == "smollm2":
        return request.getfixturevalue("smollm2_small")
    return tiny_checkpoint(*ARCHS[name])


@pytest.mark.parametrize("name", [*ARCHS, "smollm2"])
def test_each_architecture_trains_a_step_and_evaluates_an_episode(name, tiny_checkpoint, request, tmp_path):
    path = _checkpoint(name, tiny_checkpoint, request)
    expected = AutoConfig.from_pretrained(path).model_type
    out = tmp_path / "run"
    summary = grpo_retail.main([*FAST, "--model_name_or_path", str(path), "--output_dir", str(out)])
    assert summary["steps"] == 1 and len(summary["val_reward_mean@1"]) == 1
    assert AutoConfig.from_pretrained(out).model_type == expected  # the trained model is saved as that architecture
    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert {e["mode"] for e in episodes} == {"train", "eval"}
    assert all(e["error"] is None and e["turns"] >= 1 for e in episodes), [e["error"] for e in episodes]

    res = eval_retail.main(["--model_name_or_path", str(out), *EVAL, "--output_dir", str(tmp_path / "eval")])
    assert res["tasks"] == 1 and res["per_task"][0]["trials"] == 1 and res["dtype"] == "float32"


def test_eval_dtype_loads_the_weights_in_that_dtype(tiny_checkpoint, tmp_path):
    res = eval_retail.main(["--model_name_or_path", str(tiny_checkpoint()), *EVAL, "--dtype", "bfloat16",
                            "--output_dir", str(tmp_path / "eval")])
    assert res["dtype"] == "bfloat16" and res["tasks"] == 1


@pytest.fixture
def plain_checkpoint(tmp_path):
    """The tiny SinkMoe with a chat template that renders neither tools nor tool calls."""
    from modeling_sinkmoe.tiny import build_tiny_checkpoint

    path = build_tiny_checkpoint(tmp_path / "plain")
    tokenizer = AutoTokenizer.from_pretrained(path)
    tokenizer.chat_template = PLAIN_TEMPLATE
    tokenizer.save_pretrained(path)
    return path


def test_template_without_tool_calls_is_one_error_line_at_start(plain_checkpoint, tmp_path, capsys):
    grpo = [*FAST, "--model_name_or_path", str(plain_checkpoint), "--output_dir", str(tmp_path / "run")]
    err = fails_with(capsys, grpo_retail.main, grpo)
    assert f"checkpoint '{plain_checkpoint}' cannot call tools" in err and "--action_format text" in err
    assert "does not render tool calls" in err and not (tmp_path / "run").exists()
    evaluation = ["--model_name_or_path", str(plain_checkpoint), *EVAL, "--output_dir", str(tmp_path / "eval")]
    assert fails_with(capsys, eval_retail.main, evaluation) == err


def test_template_without_a_tool_call_parser_is_refused(tiny_checkpoint, tmp_path, capsys):
    """Renders tools, but TRL knows no parser for it: the agent's tool calls would all come back as text."""
    path = tmp_path / "renamed"
    tokenizer = AutoTokenizer.from_pretrained(tiny_checkpoint())
    tokenizer.chat_template = tokenizer.chat_template.replace("You are a helpful assistant.", "You help.")
    tokenizer.save_pretrained(path)
    AutoModelForCausalLM.from_pretrained(tiny_checkpoint()).save_pretrained(path)
    capsys.readouterr()  # the loading bars above
    err = fails_with(capsys, grpo_retail.main, [*FAST, "--model_name_or_path", str(path), "--output_dir",
                                                str(tmp_path / "run")])
    assert "TRL has no tool-call parser for its chat template" in err


def test_text_actions_run_with_a_template_without_tools(plain_checkpoint, tmp_path):
    out = tmp_path / "run"
    summary = grpo_retail.main([*FAST, "--model_name_or_path", str(plain_checkpoint), "--output_dir", str(out),
                                "--action_format", "text"])
    assert summary["steps"] == 1
    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert episodes and all(e["error"] is None for e in episodes)
    assert all("tool_calls" not in m for e in episodes for m in e["messages"] if m["role"] == "assistant")
