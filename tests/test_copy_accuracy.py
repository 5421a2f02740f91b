"""benchmarks/copy_accuracy.py: the argument values it finds in expert episodes, how it scores them, its output."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import copy_accuracy as ca  # noqa: E402


@pytest.fixture(scope="module")
def episode(tiny_checkpoint):
    import recipe_utils as ru

    tokenizer, eos_ids = ru.load_tokenizer(str(tiny_checkpoint()))
    (e,) = ca.record(ca.CopyArguments(task_ids=["11"]), tokenizer, eos_ids)
    return tokenizer, e


def test_argument_values_are_found_token_for_token(episode):
    tokenizer, e = episode
    spans = e["spans"]
    # Task 11's expert finds the user by email, reads two orders and exchanges items: every id comes from the user or
    # a tool result.
    assert "mia.garcia2723@example.com" in [s.value for s in spans]
    assert {s.source for s in spans} == {"conversation"}
    for s in spans:
        assert all(e["mask"][p] for p in s.positions), s
        assert tokenizer.decode([e["ids"][p] for p in s.positions]) == s.value


def test_where_a_value_comes_from(tiny_checkpoint):
    import recipe_utils as ru

    tokenizer, _ = ru.load_tokenizer(str(tiny_checkpoint()))
    prompt = tokenizer.encode("Reasons: 'ordered by mistake' or 'no longer needed'. #W42 is an example.\n"
                              "user: cancel #W2575533 please, p\n", add_special_tokens=False)
    turn = tokenizer.encode('<tool_call>\n{"name": "cancel_pending_order", "arguments": {"order_id": "#W2575533", '
                            '"reason": "ordered by mistake", "note": "#W42", "zip": "90210", "op": "p", '
                            '"quote": "say \\"hi\\""}}\n</tool_call>', add_special_tokens=False)
    spans = ca.argument_spans(tokenizer, prompt + turn, [0] * len(prompt) + [1] * len(turn), "user: cancel")
    assert {s.value: s.source for s in spans} == {"#W2575533": "conversation", "ordered by mistake": "prompt",
                                                  "#W42": "prompt", "90210": "none", "p": "conversation",
                                                  'say "hi"': "unlocated"}
    for s in spans[:-1]:  # "p" is the value, not the p of its key "op"
        assert tokenizer.decode([(prompt + turn)[p] for p in s.positions]).strip() == s.value
    assert ca.score(prompt + turn, prompt + turn, [0] * len(prompt) + [1] * len(turn), spans)["unlocated_values"] == 1
    with pytest.raises(ValueError, match="first user message is not in the rendered episode"):
        ca.argument_spans(tokenizer, prompt + turn, [0] * len(prompt) + [1] * len(turn), "user: refund")


def test_scores_read_the_guess_for_the_next_token(episode):
    _, e = episode
    ids, mask, spans = e["ids"], e["mask"], e["spans"]
    perfect = ids[1:] + [0]  # the guess at p is token p + 1
    s = ca.score(perfect, ids, mask, spans)
    assert s["agent_right"] == s["agent_tokens"] == sum(mask[1:])
    assert s["copy_values_right"] == s["copy_values"] == len(spans)
    assert s["copy_by_name"]["email"] == [1, 1] and sum(n for _, n in s["copy_by_name"].values()) == len(spans)
    wrong = list(perfect)
    first = spans[0].positions[-1]  # break the last token of one value
    wrong[first - 1] = ids[first] + 1
    s = ca.score(wrong, ids, mask, spans)
    assert s["copy_values_right"] == len(spans) - sum(first in x.positions for x in spans)
    broken = next(x.name for x in spans if first in x.positions)
    assert s["copy_by_name"][broken][0] == s["copy_by_name"][broken][1] - 1
    assert s["agent_right"] == s["agent_tokens"] - 1
    assert ca.score(ids, ids, mask, spans)["copy_values_right"] < len(spans)  # the same token is not the next one


def test_main_reads_every_model_and_writes_the_rates(tiny_checkpoint, tmp_path):
    path = str(tiny_checkpoint())
    import recipe_utils as ru

    rows = ca.main(["--models", path, path, "--task_ids", "11", "88", "--output_dir", str(tmp_path)])
    saved = json.loads((tmp_path / "copy_accuracy.json").read_text())
    assert saved["task_ids"] == ["11", "88"] and saved["split"] is None
    assert [r["model"] for r in saved["models"]] == [ru.shown_path(path)] * 2
    tokenizer, eos_ids = ru.load_tokenizer(path)
    episodes = ca.record(ca.CopyArguments(task_ids=["11", "88"]), tokenizer, eos_ids)
    assert rows[0]["copy_values"] == sum(s.source == "conversation" for e in episodes for s in e["spans"])
    assert rows[0]["agent_tokens"] == sum(sum(e["mask"][1:]) for e in episodes)
    first, second = rows
    assert {k: v for k, v in first.items() if k != "seconds"} == {k: v for k, v in second.items() if k != "seconds"}
    assert first["agent_token_accuracy"] == round(first["agent_right"] / first["agent_tokens"], 4)
    assert 0 < first["copy_values"] and 0 <= first["copy_values_exact"] <= 1
    assert sum(n for _, n in first["copy_by_name"].values()) == first["copy_values"]


def test_no_models_is_an_error():
    import recipe_utils as ru

    with pytest.raises(ru.RecipeError, match="--models needs at least one checkpoint"):
        ca.main(["--task_ids", "11"])
