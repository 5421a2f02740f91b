"""The LLM user over real HTTP servers: every fault of an endpoint, at the user's first message and mid-episode,
ends only its episode (reason `user_error`, counted, no reward, no loss) and the run goes on; a run where every call
fails stops with one error and intact checkpoints; `transformers serve` plays the user of graded retail episodes."""

import json
import logging
import subprocess
import sys
from dataclasses import replace
from functools import partial
from pathlib import Path

import gymnasium
import pytest
from transformers import AutoTokenizer, TrainerCallback

import envs
from envs.tasks import get_task
from trainer.budget import EXPERT_BUDGET
from trainer.expert import record_expert_episodes
from trainer.rendering import ChatRenderer

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))
sys.path.insert(0, str(ROOT / "benchmarks"))

import grpo_retail  # noqa: E402
import recipe_utils as ru  # noqa: E402
import user_server_benchmark  # noqa: E402
from chat_server import REPLY  # noqa: E402
from test_recipes import FAST  # noqa: E402

FAULTED, HEALTHY = "113", "76"  # retail tasks: Yara Muller's requests fault, the other task's never do
FAULT_KINDS = {"500": "server_error", "slow": "timeout", "invalid": "invalid_reply", "exit": "connection"}
WHERE = {"reset": 2, "mid_episode": 4}  # messages in the request: the user's first message, its first reply


def start_chat_server(**options) -> tuple[subprocess.Popen, str]:
    argv = [sys.executable, str(ROOT / "tests" / "chat_server.py")]
    for key, value in options.items():
        argv += [f"--{key}", str(value)]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, text=True)
    line = proc.stdout.readline()
    assert line.startswith("PORT "), line
    return proc, f"http://127.0.0.1:{int(line.split()[1])}/v1"


@pytest.fixture
def chat_server():
    procs = []

    def start(**options):
        proc, api_base = start_chat_server(**options)
        procs.append(proc)
        return proc, api_base

    yield start
    for proc in procs:
        proc.kill()
        proc.wait()


@pytest.fixture(scope="module")
def renderer(tiny_checkpoint):
    tokenizer = AutoTokenizer.from_pretrained(tiny_checkpoint())
    return ChatRenderer(tokenizer, [tokenizer.eos_token_id])


def oracle_episodes(renderer, api_base, rows, budgets=None, **user):
    user = {"model": "served-user", "api_base": api_base, "timeout_s": 1.0, "max_retries": 1, "backoff_s": 0.05,
            **user}
    factory = partial(gymnasium.make, "SinkFlex/Tau2Retail-v0", user="openai", **user)
    solved, unsolved = record_expert_episodes(factory, renderer, rows,
                                              lambda row: envs.OracleAgent(get_task("retail", row["task_id"])),
                                              budgets or replace(EXPERT_BUDGET, max_turns=12, env_timeout_s=30))
    return {e.row["task_id"]: e for e in solved + unsolved}


@pytest.mark.parametrize("where", WHERE)
@pytest.mark.parametrize("fault", FAULT_KINDS)
def test_a_user_endpoint_fault_ends_only_its_episode_with_a_clear_reason(fault, where, chat_server, renderer,
                                                                         caplog):
    _, api_base = chat_server(fault=fault, match="Yara Muller", from_message=WHERE[where], delay=3)
    rows = [{"task_id": FAULTED}, {"task_id": HEALTHY}]
    with caplog.at_level(logging.WARNING, logger="trainer.rollout"):
        episodes = oracle_episodes(renderer, api_base, rows)
    lost = episodes[FAULTED]
    assert lost.reason == "user_error" and lost.failed and lost.reward == 0.0
    assert lost.error.startswith("reset:" if where == "reset" else "step:"), lost.error
    assert f"({FAULT_KINDS[fault]}, {FAULT_KINDS[fault]})" in lost.error, lost.error  # both attempts, by kind
    assert "127.0.0.1" in lost.error and "served-user" in lost.error  # which endpoint and which model
    assert (lost.turns > 0) == (where == "mid_episode")
    lines = [r for r in caplog.records if "ended by user_error" in r.getMessage()]
    other = episodes[HEALTHY]
    if fault == "exit":  # the server is gone for everyone: the other episode ends the same way unless it had finished
        assert other.reason in ("user_error", "complete")
        assert len(lines) == 1 + (other.reason == "user_error")
    else:
        assert (other.reason, other.reward) == ("complete", 1.0)
        assert len(lines) == 1 and FAULTED in lines[0].getMessage()
        usage = other.info
        assert usage["user_calls"] >= 3 and usage["user_prompt_tokens"] > 1000 and usage["user_completion_tokens"] > 0


def test_a_slow_but_bounded_user_is_waited_for_not_timed_out_by_the_env_pool(chat_server, renderer):
    # The env pool's watchdog (0.5 s) is shorter than one user call (1.2 s): the env adds its user's own bound.
    _, api_base = chat_server(fault="slow", delay=1.2)
    budgets = replace(EXPERT_BUDGET, max_turns=12, env_timeout_s=0.5)
    (episode,) = oracle_episodes(renderer, api_base, [{"task_id": HEALTHY}], budgets, timeout_s=5).values()
    assert (episode.reason, episode.reward) == ("complete", 1.0), episode.error


def test_user_usage_is_in_the_env_info_and_the_episode_record(chat_server, renderer):
    from trainer.metrics import episode_record

    _, api_base = chat_server()
    (episode,) = oracle_episodes(renderer, api_base, [{"task_id": HEALTHY}]).values()
    record = episode_record(episode, 0, "train", 0)
    replies = sum(1 for m in episode.messages if m["role"] == "user")  # the first message and every reply
    assert record["user_usage"]["calls"] == replies
    assert record["user_usage"]["completion_tokens"] == len(REPLY.split()) * replies  # the server's figures, summed
    assert record["user_usage"]["prompt_tokens"] == episode.info["user_prompt_tokens"] > 0


# ------------------------------------------------------------------------------------------- in training


def grpo_argv(api_base: str, output_dir: Path, *extra: str) -> list[str]:
    user = {"user": "openai", "model": "served-user", "api_base": api_base, "timeout_s": 5, "max_retries": 1,
            "backoff_s": 0.05}
    return [*FAST, "--task_ids", "create_task_1", "update_task_1", "--per_device_train_batch_size", "4",
            "--env_kwargs", json.dumps(user), "--output_dir", str(output_dir), "--log_episodes_steps", "1", *extra]


def test_training_goes_on_past_faulted_episodes_which_get_no_reward_and_no_loss(chat_server, tiny_checkpoint,
                                                                                 tmp_path, monkeypatch):
    from trainer import adapter

    _, api_base = chat_server(fault="500", match="Create a new task called", from_message=4)
    seen = []
    real = adapter.rollout_output
    monkeypatch.setattr(adapter, "rollout_output", lambda **kw: seen.append(kw) or real(**kw))
    summary = grpo_retail.main(grpo_argv(api_base, tmp_path, "--model_name_or_path", str(tiny_checkpoint()),
                                         "--max_turns", "3", "--turn_truncation", "continue",
                                         "--mask_truncated_episodes", "false"))
    assert summary["steps"] == 1 and (tmp_path / "model.safetensors").exists()
    train = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    train = [e for e in train if e["mode"] == "train"]
    assert len(train) == 4  # nothing lost
    reasons = {(e["row"]["task_id"], e["termination_reason"]) for e in train}
    assert ("create_task_1", "user_error") in reasons and all(t != "create_task_1" or r == "user_error"
                                                             for t, r in reasons)
    assert any(t == "update_task_1" and r != "user_error" for t, r in reasons)
    (out,) = [kw for kw in seen if len(kw["env_reward"]) == 4]
    for reward, mask, e in zip(out["env_reward"], out["env_mask"], train, strict=True):
        faulted = e["termination_reason"] == "user_error"
        assert (reward is None) == faulted and (sum(mask) == 0 or not faulted)
    assert any(sum(mask) > 0 for mask in out["env_mask"])  # the healthy episodes still train


def test_a_run_whose_user_calls_all_fail_stops_with_one_error_and_intact_checkpoints(chat_server, tiny_checkpoint,
                                                                                   tmp_path, capsys):
    proc, api_base = chat_server()

    class KillServerAfterFirstSave(TrainerCallback):
        def on_save(self, args, state, control, **kwargs):
            proc.kill()
            proc.wait()

    argv = grpo_argv(api_base, tmp_path, "--model_name_or_path", str(tiny_checkpoint()), "--max_steps", "2",
                     "--eval_steps", "100")
    with pytest.raises(SystemExit) as exit_info:
        ru.run_main(lambda: grpo_retail.main(argv, callbacks=(KillServerAfterFirstSave(),)))
    assert exit_info.value.code == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]  # (and progress bars)
    assert len(err) == 1 and err[0].startswith("error: every episode of the training batch of step 2"), err
    assert "user_error" in err[0] and "(connection, connection)" in err[0]
    assert [p.name for p in ru.complete_checkpoints(str(tmp_path))] == ["checkpoint-1"]
    from transformers import AutoModelForCausalLM

    AutoModelForCausalLM.from_pretrained(tmp_path / "checkpoint-1")  # intact
    lines = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sum(e["termination_reason"] == "user_error" for e in lines) == 4  # the failed batch is on disk


# ------------------------------------------------------------------------------------------- transformers serve


def served_oracle_episodes(checkpoint: Path, renderer, tasks: list[str], max_tokens: int, continuous_batching: bool):
    """Oracle episodes whose user is `transformers serve` with `checkpoint` on a free port."""
    proc, api_base = user_server_benchmark.start_server(str(checkpoint), continuous_batching)
    try:
        return oracle_episodes(renderer, api_base, [{"task_id": t} for t in tasks], model=str(checkpoint),
                               timeout_s=120, max_tokens=max_tokens)
    finally:
        proc.kill()
        proc.wait()


def check_graded(episodes: dict, tasks: list[str]) -> None:
    assert sorted(episodes) == sorted(set(tasks))
    for e in episodes.values():
        assert (e.reason, e.reward, e.error) == ("complete", 1.0, None)  # tau2's grader, on the oracle's actions
        assert e.info["user_calls"] >= 3 and e.info["user_prompt_tokens"] > 300 * e.info["user_calls"]
        assert e.info["user_completion_tokens"] > 0  # the server's usage fields, per call


def test_transformers_serve_plays_the_user_of_graded_retail_episodes(tiny_checkpoint, renderer):
    # A tiny random Llama behind the real server: HTTP, litellm, tau2's simulator and grader are the real path.
    tasks = ["113", "76", "81", "88"]
    check_graded(served_oracle_episodes(tiny_checkpoint("llama", "llama3_1"), renderer, tasks, 8, False), tasks)


@pytest.mark.slow
def test_transformers_serve_with_smollm2_plays_the_user(smollm2_checkpoint, renderer):
    tasks = ["113", "76", "81", "88"]
    check_graded(served_oracle_episodes(smollm2_checkpoint, renderer, tasks, 32, True), tasks)


def test_user_server_benchmark_runs_both_ways_against_a_running_server(chat_server, tmp_path):
    # Every call takes 1 s; two episodes of one task make their user calls on the same turns, so they overlap.
    _, api_base = chat_server(fault="slow", delay=1.0)
    result = user_server_benchmark.main(["--api_base", api_base, "--model", "served-user", "--episodes", "2",
                                         "--task_ids", "113", "--output_dir", str(tmp_path)])
    parallel, sequential = result["runs"]["parallel"], result["runs"]["sequential"]
    assert parallel["rewards"] == sequential["rewards"] == [1.0] * 2  # the oracle, graded by tau2
    assert parallel["calls"] == sequential["calls"] >= 6 and (parallel["workers"], sequential["workers"]) == (2, 1)
    assert sequential["seconds"] >= 1.0 * sequential["calls"] and result["speedup"] > 1.15
    assert json.loads((tmp_path / "user_server_benchmark.json").read_text())["runs"] == result["runs"]


def test_failed_episodes_are_counted_beside_the_reward_not_averaged_into_it():
    from accelerate import Accelerator

    from trainer.episode import Episode
    from trainer.metrics import EpisodeMetrics

    episodes = [Episode(row={"task_id": str(i)}, prompt_ids=[1]) for i in range(4)]
    for e, (reason, reward) in zip(episodes, [("complete", 1.0), ("complete", 0.0), ("user_error", 0.0),
                                              ("env_timeout", 0.0)], strict=True):
        e.finish(reason, reward)
    episodes[0].info = {"user_calls": 3, "user_prompt_tokens": 900, "user_completion_tokens": 30}
    metrics = EpisodeMetrics(Accelerator(cpu=True), 1.0, 8)
    out = metrics.compute(episodes, "train")
    assert (out["episode/reward_mean"], out["episode/success_rate"], out["episode/failed_ratio"]) == (0.5, 0.5, 0.5)
    assert out["traces/trajectory_reward_proxy"] == 0.5 and list(metrics.window) == [1.0, 0.0]
    assert out["episode/termination/user_error"] == out["episode/termination/env_timeout"] == 0.25
    assert (out["user/calls_mean"], out["user/prompt_tokens_mean"]) == (0.75, 225.0)
