"""Tau2Env on tau2's telecom domain: a user who acts through tau2's user tools, graded by tau2's env assertions."""

import json

import numpy as np
import pytest
from tau2.data_model.message import ToolMessage, UserMessage
from tau2.registry import registry

import envs
from envs.oracle import OracleAgent, user_request
from envs.tasks import domain_data, load_tasks
from envs.users import ScriptedUser

# Every telecom task is attainable by the oracle with the scripted user (the empty set keeps the check explicit).
UNATTAINABLE_TELECOM = set()
# The MMS task with the most user actions: airplane mode, network mode, wifi calling, APN, reboot, app permission,
# SIM, roaming on the user's side; refuel and roaming on the agent's.
TASK = ("[mms_issue]airplane_mode_on|bad_network_preference|bad_wifi_calling|break_apn_mms_setting|"
        "break_app_storage_permission|data_usage_exceeded|unseat_sim_card|user_abroad_roaming_disabled_off[PERSONA:Easy]")


@pytest.fixture(scope="module")
def env():
    return envs.Tau2Env(domain="telecom", split="base", max_turns=60)


def _oracle(task_id):
    agent = OracleAgent(domain_data("telecom").tasks[task_id], "telecom")
    return [agent.act() for _ in range(len(agent))]


def _play(env, task_id, actions):
    observations = [env.reset(options={"task_id": task_id})[0]]
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        if terminated or truncated:
            return reward, info, observations
    raise AssertionError("episode did not end")


def test_telecom_splits_and_user_tools_are_tau2s():
    data = domain_data("telecom")
    splits = registry.get_task_splits_loader("telecom")()
    assert len(data.splits["base"]) == 114 and set(data.splits["train"]) == set(splits["train"])
    stock = registry.get_env_constructor("telecom")()
    assert {t.name for t in data.user_tools} == set(stock.user_tools.get_tools())
    assert {t["function"]["name"] for t in data.tool_schemas} == set(stock.tools.get_tools())  # the agent's only


def test_oracle_scores_one_on_every_attainable_telecom_task(env):
    failures = {}
    for task_id in load_tasks("telecom", "base")["task_id"]:
        reward, info, _ = _play(env, task_id, _oracle(task_id))
        if reward != 1.0:
            failures[task_id] = info["reward_info"]
    assert set(failures) == UNATTAINABLE_TELECOM, failures


def test_user_actions_are_recorded_as_tau2_records_them_and_hidden_from_the_agent(env):
    reward, info, observations = _play(env, TASK, _oracle(TASK))
    assert reward == 1.0 and info["user_tool_calls"] == 8 and info["user_tool_errors"] == 0
    messages = env.simulation.messages
    user_calls = [m for m in messages if isinstance(m, UserMessage) and m.tool_calls]
    assert [c.name for m in user_calls for c in m.tool_calls][:2] == ["toggle_airplane_mode", "set_network_mode_preference"]
    assert all(c.requestor == "user" for m in user_calls for c in m.tool_calls)
    for i, m in enumerate(messages):  # each user call is answered by a tool message to the user, as in tau2
        if m in user_calls:
            assert isinstance(messages[i + 1], ToolMessage) and messages[i + 1].requestor == "user"
    # The agent sees text from the user only: no tool role, no tool_calls, for what the user did on its phone.
    agent_side = [m for obs in observations for m in obs if m["role"] != "system"]
    assert all(m["role"] in ("user", "tool") for m in agent_side)
    assert not any("tool_calls" in m for m in agent_side)
    user_tool_names = {t.name for t in domain_data("telecom").user_tools}
    assert not any(m["role"] == "tool" and m["name"] in user_tool_names for m in agent_side)
    # The airplane mode result reaches the agent only as the user's words.
    assert any(m["role"] == "user" and "Airplane Mode is now OFF" in m["content"] for m in agent_side)


def test_missing_or_wrong_user_action_scores_zero(env):
    plan = _oracle(TASK)
    request = next(i for i, a in enumerate(plan) if "set_network_mode_preference" in (a.get("content") or ""))
    missing = plan[:request] + plan[request + 1:]
    reward, info, _ = _play(env, TASK, missing)
    assert reward == 0.0 and not all(c["met"] for c in info["reward_info"]["env_assertions"])
    wrong = list(plan)
    wrong[request] = {"role": "assistant", "content": user_request("set_network_mode_preference", {"mode": "2g_only"})}
    reward, info, _ = _play(env, TASK, wrong)
    assert reward == 0.0 and info["user_tool_calls"] == 8
    calls = [c for m in env.simulation.messages if isinstance(m, UserMessage) and m.tool_calls for c in m.tool_calls]
    assert {"mode": "2g_only"} in [c.arguments for c in calls if c.name == "set_network_mode_preference"]


def test_scripted_user_acts_on_named_tools_with_given_or_gold_arguments():
    task = domain_data("telecom").tasks[TASK]
    user = ScriptedUser()
    user.tools = domain_data("telecom").user_tools
    user.reset(task, np.random.default_rng(0))

    def calls(text):
        reply = user.respond([{"role": "assistant", "content": "hi"}, {"role": "assistant", "content": text}])
        return [(c["function"]["name"], c["function"]["arguments"]) for c in reply["tool_calls"]] if isinstance(reply, dict) else reply

    # Spaced name, gold arguments; the longer "toggle data saver mode" is not read as "toggle data".
    assert calls("Could you toggle data saver mode, then reboot device?") == [("toggle_data_saver_mode", {}),
                                                                            ("reboot_device", {})]
    assert calls("Please set_network_mode_preference.") == [("set_network_mode_preference", {"mode": "4g_5g_preferred"})]
    assert calls('Run set_network_mode_preference with {"mode": "3g_only"}') == [("set_network_mode_preference",
                                                                                 {"mode": "3g_only"})]
    # Asked again without arguments: the ones it used last time. Negated: not done.
    assert calls("Please set network mode preference again.") == [("set_network_mode_preference",
                                                                   {"mode": "3g_only"})]
    assert calls("Please do NOT toggle airplane mode, and don't reboot device yet.") == user._reason
    # A tool that needs arguments, named without any, never used and with no pending gold action: not called.
    assert calls("Now check_app_status please.") == user._reason
    assert calls("Can you check_status_bar and run_speed_test?") == [("check_status_bar", {}), ("run_speed_test", {})]
    # After its calls it reports each result verbatim.
    report = user.respond([{"role": "tool", "name": "check_status_bar", "content": "Status Bar: 📶  No Signal"}])
    assert report == "I did that. check_status_bar: Status Bar: 📶 No Signal"


class _Misbehaving(ScriptedUser):
    """Answers the agent's second message with ``self.replies`` in turn (then forever with the last one)."""

    replies: list = []

    def respond(self, dialogue):
        if sum(m["role"] == "assistant" for m in dialogue) < 3:
            return super().respond(dialogue)
        done = sum(m["role"] == "tool" for m in dialogue)
        return self.replies[min(done, len(self.replies) - 1)]


def _call(name, arguments):
    return {"type": "function", "function": {"name": name, "arguments": arguments}}


@pytest.mark.parametrize("reply, error", [
    ({"role": "user", "tool_calls": [_call("launch_rocket", {})]}, "launch_rocket"),
    ({"role": "user", "tool_calls": [_call("set_network_mode_preference", {})]}, "missing 1 required"),
    ({"role": "user", "tool_calls": [_call("grant_app_permission", "{not json")]}, "not valid JSON"),
])
def test_bad_user_tool_calls_come_back_to_the_user_as_errors(reply, error):
    user = _Misbehaving()
    user.replies = [reply, "I tried, it did not work."]
    env = envs.Tau2Env(domain="telecom", split="base", user=user, max_turns=10)
    env.reset(options={"task_id": TASK})
    env.step("Hello")
    obs, _, terminated, truncated, info = env.step("Please try something on your phone.")
    assert obs == [{"role": "user", "content": "I tried, it did not work."}]
    assert info["user_tool_calls"] == 1 and info["user_tool_errors"] == 1
    assert error in env._dialogue[-2]["content"] and env._dialogue[-2]["role"] == "tool"
    _, reward, terminated, _, info = env.step("Thank you. ###STOP###")
    assert terminated and reward == 0.0 and "error" not in info["reward_info"]  # tau2 replayed the episode


def test_a_user_that_never_stops_calling_tools_is_cut_off():
    user = _Misbehaving()
    user.replies = [{"role": "user", "content": "one more", "tool_calls": [_call("check_status_bar", {})]}]
    env = envs.Tau2Env(domain="telecom", split="base", user=user, max_turns=10, max_user_tool_calls=3)
    env.reset(options={"task_id": TASK})
    env.step("Hello")
    obs, *_, info = env.step("What does your phone show?")
    assert obs == [{"role": "user", "content": "one more"}]
    assert info["user_tool_calls"] == 3 and info["user_tool_errors"] == 1


@pytest.mark.parametrize("reply, error", [(42, "returned a int"), ({"role": "assistant", "content": "hi"},
                                                                   "not a user message.*role must be 'user'")])
def test_user_reply_that_is_not_a_user_message_is_a_clear_error(reply, error):
    user = _Misbehaving()
    user.replies = [reply]
    env = envs.Tau2Env(domain="telecom", split="base", user=user)
    env.reset(options={"task_id": TASK})
    env.step("Hello")
    with pytest.raises(envs.UserSimulatorError, match=error):
        env.step("Anything?")


def test_users_without_tools_cannot_act_and_keep_their_retail_replies():
    # A retail user's tool call would be replayed by tau2 as if it were a gold action: it never runs.
    user = _Misbehaving()
    user.replies = [{"role": "user", "content": "ok", "tool_calls": [_call("cancel_pending_order", {
        "order_id": "#W5918442", "reason": "no longer needed"})]}]
    env = envs.Tau2Env(domain="retail", split="base", user=user)
    env.reset(options={"task_id": "0"})
    env.step("Hello")
    obs, *_, info = env.step("Anything?")
    assert obs == [{"role": "user", "content": "ok"}] and (info["user_tool_calls"], info["user_tool_errors"]) == (0, 1)
    assert not any(isinstance(m, UserMessage) and m.tool_calls for m in env._trajectory)
    # "phone number" is an identity question only where accounts are found by it (telecom).
    retail = ScriptedUser()
    retail.reset(domain_data("retail").tasks["0"], np.random.default_rng(0))
    wrap_up = "Your exchange has been processed; we will text the phone number on file."
    assert "###STOP###" in retail.respond([{"role": "assistant", "content": "hi"}, {"role": "assistant", "content": wrap_up}])


def test_telecom_episode_json_round_trips_through_tau2(env):
    # The recorded trajectory is a valid tau2 SimulationRun: it serializes and reloads with the user's calls.
    _play(env, TASK, _oracle(TASK))
    from tau2.data_model.simulation import SimulationRun

    again = SimulationRun.model_validate(json.loads(env.simulation.model_dump_json()))
    assert sum(bool(m.tool_calls) for m in again.messages if isinstance(m, UserMessage)) == 8


def test_openai_user_calls_user_tools_through_tau2s_simulator(monkeypatch):
    # tau2's own UserSimulator drives the endpoint; only its LLM call is replaced (no network here).
    import tau2.user.user_simulator as tau2_user
    from tau2.data_model.message import AssistantMessage, ToolCall

    seen = []

    def fake_generate(model, messages, tools=None, **kwargs):
        seen.append((messages, tools))
        if len(seen) == 2:
            return AssistantMessage(role="assistant", content=None,
                                    tool_calls=[ToolCall(id="u1", name="check_status_bar", arguments={})])
        return AssistantMessage(role="assistant", content=f"reply {len(seen)}")

    monkeypatch.setattr(tau2_user, "generate", fake_generate)
    env = envs.Tau2Env(domain="telecom", split="base", user="openai", model="m", api_base="http://127.0.0.1:9/v1")
    env.reset(options={"task_id": TASK})
    obs, *_, info = env.step("What does your status bar show?")
    assert obs == [{"role": "user", "content": "reply 3"}] and info["user_tool_calls"] == 1
    assert "toggle_airplane_mode" in {t.name for t in seen[0][1]}  # the user's tools went to the LLM
    tool_results = [m for m in seen[2][0] if m.role == "tool"]
    assert len(tool_results) == 1 and "Airplane Mode" in tool_results[0].content  # and the result came back to it
    calls = [c for m in env._trajectory if isinstance(m, UserMessage) and m.tool_calls for c in m.tool_calls]
    assert [(c.name, c.requestor) for c in calls] == [("check_status_bar", "user")]


def test_hf_user_parses_tool_calls_from_its_chat_template(tmp_path):
    import torch

    from modeling_sinkmoe import tiny

    path = tiny.build_tiny_checkpoint(tmp_path / "tiny", arch="llama")
    env = envs.Tau2Env(domain="telecom", split="base", user="hf", model=str(path), max_new_tokens=8)
    user = env.user
    scripted = ["Hi, I have no signal.", '<tool_call>\n{"name": "check_status_bar", "arguments": {}}\n</tool_call>',
                "It shows airplane mode."]
    prompts = []

    def generate(input_ids, **kwargs):  # a model that says what we script, through the real template and parser
        prompts.append(user.tokenizer.decode(input_ids[0]))
        text = scripted[len(prompts) - 1] + "<|im_end|>"
        reply = user.tokenizer(text, return_tensors="pt", add_special_tokens=False)["input_ids"]
        return torch.cat([input_ids, reply], dim=1)

    user.model.generate = generate
    env.reset(options={"task_id": TASK})
    obs, *_, info = env.step("What does your status bar show?")
    assert obs == [{"role": "user", "content": "It shows airplane mode."}] and info["user_tool_calls"] == 1
    assert '"name": "toggle_airplane_mode"' in prompts[0]  # the user's tools are in its prompt
    assert "You have some tools to perform the actions on your end" in prompts[0]  # with tau2's guidelines for them
    assert "Airplane Mode" in prompts[-1].split("<tool_response>")[-1]  # the result is in the next one
