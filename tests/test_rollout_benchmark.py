"""The rollout benchmark end to end at a small size: its scripted episodes are the expert's, its counts add up."""

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # what the benchmark puts there itself

import recipe_utils as ru  # noqa: E402
import rollout_benchmark as rb  # noqa: E402


def test_scripts_rebuild_the_expert_episode_token_for_token():
    """Observations are cut from the recorded episode: the expert's replies put back in between give it again."""
    import gymnasium

    import envs
    from envs.tasks import get_task
    from trainer.budget import EXPERT_BUDGET
    from trainer.expert import record_expert_episodes
    from trainer.rendering import ChatRenderer

    tokenizer, eos = ru.load_tokenizer(str(ru.default_tiny_checkpoint()))
    (episode,), _ = record_expert_episodes(
        lambda: gymnasium.make(rb.ENV_ID, user="scripted"), ChatRenderer(tokenizer, eos), [{"task_id": "66"}],
        lambda row: envs.OracleAgent(get_task("retail", row["task_id"]), "retail"), EXPERT_BUDGET)
    (script,) = rb.scripts_from_expert([episode], None)
    completion = episode.token_ids[len(episode.prompt_ids):]
    replies, run = [], []
    for token, sampled in zip(completion, episode.env_mask, strict=True):
        if sampled:
            run.append(token)
        elif run:
            replies.append(run)
            run = []
    replies.append(run)
    rebuilt = list(script.prompt)
    for i, reply in enumerate(replies):
        rebuilt += reply + (script.observations[i] if i < len(script.observations) else [])
    assert script.turns == episode.turns == len(replies) >= 8
    assert rebuilt == episode.token_ids
    (cut,) = rb.scripts_from_expert([episode], 3)
    assert cut.turns == 3 and cut.observations == script.observations[:2]


def test_benchmark_reads_each_token_once_and_matches_the_cacheless_replies(tmp_path):
    result = rb.main(["--task_ids", "66", "--group_size", "2", "--max_turns", "3", "--reply_tokens", "4",
                      "--output_dir", str(tmp_path)])
    assert json.loads((tmp_path / "rollout_benchmark.json").read_text()) == json.loads(json.dumps(result))
    assert "| on |" in (tmp_path / "rollout_benchmark.md").read_text()
    off, on = result["modes"]["off"], result["modes"]["on"]
    final = result["final_tokens_per_episode"]
    # off re-reads the 7K-token prompt every turn; on reads each episode once but its last sampled token, and the
    # group's shared prompt (all but its last token, which each episode's first generate feeds) once for both
    assert off["read_over_final"] > 2.5
    assert on["tokens_read_per_episode"] == final - 1 - (result["prompt_tokens"] - 1) / 2
    assert on["same_replies"] == "6/6"
    assert result["logprobs"]["tokens"] == 2 * 3 * 4 and result["logprobs"]["max_abs"] < 1e-4


def test_bad_arguments_fail_with_one_clear_error(tmp_path):
    with pytest.raises(ru.RecipeError, match="modes must be off/on"):
        rb.main(["--modes", "fast", "--output_dir", str(tmp_path)])
    with pytest.raises(ru.RecipeError, match="unknown retail task ids: nope"):
        rb.main(["--task_ids", "nope", "--output_dir", str(tmp_path)])
    assert not any(tmp_path.iterdir())
