"""ToyToolEnv: protocol, reward shaping, bad input, gymnasium checks (no tau2 involved)."""

import subprocess
import sys

import gymnasium as gym
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env

import envs
from envs.toy import NEAR_MISS_SCALE, SECOND_TRY_DISCOUNT, ToyToolEnv, toy_tasks


def _call(name, arguments="{}", call_id="c1"):
    return {"role": "assistant", "content": None,
            "tool_calls": [{"id": call_id, "type": "function", "function": {"name": name, "arguments": arguments}}]}


def test_toy_does_not_import_tau2():
    # The trainer's learning tests must not pay for tau2/litellm; envs.__init__ imports them lazily.
    assert envs.ToyToolEnv is ToyToolEnv
    code = "import sys, gymnasium, envs; gymnasium.make('SinkFlex/ToyTool-v0').reset(seed=0); print('tau2' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == "False"


def test_reset_observation_and_tools():
    env = ToyToolEnv()
    obs, info = env.reset(seed=0, options={"task_id": "toy-1"})
    assert [m["role"] for m in obs] == ["system", "user"]
    assert "order" in obs[1]["content"]
    assert info["tools"][0]["function"]["name"] == "lookup"
    assert info["task_id"] == "toy-1" and info["turns"] == 0


def test_keyword_first_try_scores_one():
    env = ToyToolEnv()
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step("ORDER!")
    assert (reward, terminated, truncated) == (1.0, True, False)
    assert info["termination_reason"] == "hit"


def test_tool_call_scores_and_returns_tool_message():
    env = ToyToolEnv()
    env.reset(seed=0)
    obs, reward, terminated, _, info = env.step(_call("lookup", '{"query": "capital"}'))
    assert reward == 1.0 and terminated
    assert obs[0]["role"] == "tool" and obs[0]["tool_call_id"] == "c1"
    assert info["tool_calls"] == 1 and info["invalid_actions"] == 0


def test_second_try_discount_and_near_miss():
    env = ToyToolEnv()
    env.reset(seed=0)
    obs, reward, terminated, _, _ = env.step("london")
    assert (reward, terminated) == (0.0, False) and obs[-1]["role"] == "user"
    _, reward, terminated, _, _ = env.step("my order")
    assert terminated and reward == SECOND_TRY_DISCOUNT

    env.reset(seed=0)
    env.step("ord")
    _, reward, terminated, _, info = env.step("nothing")
    assert terminated and info["termination_reason"] == "no_hit"
    assert reward == pytest.approx(NEAR_MISS_SCALE * 3 / 5)


def test_rewards_vary_across_random_replies():
    # GRPO needs within-group variance: random short replies must not all score the same.
    env = ToyToolEnv(max_turns=1)
    env.action_space.seed(0)
    rewards = set()
    for _ in range(30):
        env.reset(seed=0)
        rewards.add(env.step(env.action_space.sample())[1])
    assert len(rewards) > 1


@pytest.mark.parametrize(
    "action, fragment",
    [
        (_call("lookup", "{not json"), "not valid JSON"),
        (_call("nope"), "not found"),
        ({"role": "assistant", "content": "  "}, "empty message"),
        (42, "must be a str"),
    ],
)
def test_bad_actions_become_tool_errors(action, fragment):
    env = ToyToolEnv()
    env.reset(seed=0)
    obs, reward, terminated, _, info = env.step(action)
    assert not terminated and reward == 0.0
    assert info["invalid_actions"] == 1
    assert any(m["role"] == "tool" and fragment in m["content"] for m in obs)


def test_step_after_end_and_unknown_task():
    env = ToyToolEnv()
    with pytest.raises(ResetNeeded):
        env.step("order")
    env.reset(seed=0)
    env.step("order")
    with pytest.raises(ResetNeeded):
        env.step("order")
    for bad in ("toy-x", "retail-1"):
        with pytest.raises(ValueError, match=bad):
            env.reset(options={"task_id": bad})


def test_tasks_dataset_rows_reset():
    tasks = toy_tasks(100)
    env = ToyToolEnv(num_tasks=8)
    for row in tasks:
        _, info = env.reset(options=row)
        assert info["task_id"] == row["task_id"]


def test_check_env_registered_toy():
    env = gym.make("SinkFlex/ToyTool-v0")
    check_env(env.unwrapped)
