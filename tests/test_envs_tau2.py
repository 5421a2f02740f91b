"""Tau2Env on the real tau2-bench retail domain: protocol, oracle scores, grading, bad input, isolation, users."""

import json
import os
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env
from tau2.data_model.message import ToolCall
from tau2.registry import registry

import envs
from envs.oracle import OracleAgent, final_message
from envs.tasks import domain_data, fresh_environment, load_tasks
from envs.users import ScriptedUser, UserSimulatorError, make_user

# Every retail task is attainable by the oracle: tau2's retail grading is DB hash + communicate_info
# substrings, both reproducible from the gold actions. (The empty list keeps this check explicit.)
UNATTAINABLE_RETAIL = {}


@pytest.fixture(scope="module")
def env():
    return envs.Tau2Env(domain="retail", split="base", max_turns=60)


def _call(name, arguments, call_id="c1"):
    if not isinstance(arguments, str):
        arguments = json.dumps(arguments)
    return {"role": "assistant", "content": None,
            "tool_calls": [{"id": call_id, "type": "function", "function": {"name": name, "arguments": arguments}}]}


def _run(env, task_id, actions):
    """Play ``actions`` (an iterator) until the episode ends; return the last step."""
    obs, info = env.reset(options={"task_id": task_id})
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            return obs, reward, terminated, truncated, info
    raise AssertionError("episode did not end")


def _oracle_actions_for(task, domain):
    agent = OracleAgent(task, domain)
    return [agent.act() for _ in range(len(agent))]


def _oracle_actions(task):
    return _oracle_actions_for(task, "retail")


# ------------------------------------------------------------------------------------------ data and protocol


def test_retail_splits_match_tau2():
    train, test, base = (load_tasks("retail", s)["task_id"] for s in ("train", "test", "base"))
    assert (len(train), len(test), len(base)) == (74, 40, 114)
    assert not set(train) & set(test) and set(train) | set(test) == set(base)


@pytest.mark.parametrize("env_id", sorted(envs.ENV_IDS))
def test_registered_ids_pass_check_env(env_id):
    check_env(gym.make(env_id).unwrapped)


def test_reset_returns_policy_user_message_and_tools(env):
    obs, info = env.reset(options={"task_id": "0"})
    assert [m["role"] for m in obs] == ["system", "user"]
    assert domain_data("retail").policy in obs[0]["content"]
    assert "W2378156" in obs[1]["content"]  # the scripted user opens with the task's reason for calling
    names = {t["function"]["name"] for t in info["tools"]}
    assert len(names) == 15 and "exchange_delivered_order_items" in names
    assert all(t["type"] == "function" and "parameters" in t["function"] for t in info["tools"])
    assert (info["turns"], info["tool_calls"], info["invalid_actions"]) == (0, 0, 0)


def test_reset_samples_from_split_with_np_random():
    env = envs.Tau2Env(domain="retail", split="test")
    test_ids = set(load_tasks("retail", "test")["task_id"])
    seen = {env.reset(seed=s)[1]["task_id"] for s in range(12)}
    assert seen <= test_ids and len(seen) > 1
    assert env.reset(seed=3)[1]["task_id"] == env.reset(seed=3)[1]["task_id"]


def test_dataset_rows_are_reset_options():
    env = envs.Tau2Env(domain="retail", split="train")
    row = load_tasks("retail", "train")[5]
    assert env.reset(options=row)[1]["task_id"] == row["task_id"]


def test_tool_message_text_is_tau2s(env):
    env.reset(options={"task_id": "0"})
    obs, reward, terminated, _, info = env.step(_call("get_order_details", {"order_id": "#W2378156"}))
    stock = registry.get_env_constructor("retail")().get_response(
        ToolCall(id="c1", name="get_order_details", arguments={"order_id": "#W2378156"}))
    assert obs == [{"role": "tool", "name": "get_order_details", "content": stock.content, "tool_call_id": "c1"}]
    assert (reward, terminated, info["tool_calls"], info["invalid_actions"]) == (0.0, False, 1, 0)


_NO_NETWORK = """
import socket
attempts = []
def refuse(*args, **kwargs):  # litellm swallows network errors, so record the attempt as well
    attempts.append(args)
    raise RuntimeError("network access attempted")
socket.socket.connect = socket.socket.connect_ex = socket.create_connection = socket.getaddrinfo = refuse
import envs
env = envs.Tau2Env(domain="retail", split="base")
obs, info = env.reset(options={"task_id": "16"})
agent = envs.OracleAgent(env.task)
done = False
while not done:
    obs, reward, terminated, truncated, info = env.step(agent.act(obs, info))
    done = terminated or truncated
import os
print(os.environ["LITELLM_LOCAL_MODEL_COST_MAP"], len(attempts), reward)
"""


def test_import_and_episode_never_touch_the_network():
    # Without the variable set by the caller (conftest sets it): ``import envs`` must set it itself.
    environ = {k: v for k, v in os.environ.items() if k != "LITELLM_LOCAL_MODEL_COST_MAP"}
    out = subprocess.run([sys.executable, "-c", _NO_NETWORK], capture_output=True, text=True, timeout=120, env=environ)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "True 0 1.0"
    assert "remote model cost map" not in out.stderr  # litellm fetches it with its own (non-socket) client


# ------------------------------------------------------------------------------------------ oracle and grading


def _oracle_sweep(env, task_ids):
    failures = {}
    for task_id in task_ids:
        _, reward, terminated, _, info = _run(env, task_id, _oracle_actions(domain_data("retail").tasks[task_id]))
        assert terminated and info["termination_reason"] == "agent_stop"
        if reward != 1.0:
            failures[task_id] = info["reward_info"]
    assert set(failures) == set(UNATTAINABLE_RETAIL) & set(task_ids), failures
    # Hundreds of episodes later the shared pristine DB is still exactly tau2's.
    assert domain_data("retail").pristine_db.model_dump() == registry.get_env_constructor("retail")().tools.db.model_dump()


def test_oracle_scores_one_on_every_attainable_retail_task(env):
    _oracle_sweep(env, load_tasks("retail", "base")["task_id"])


@pytest.mark.parametrize("domain", ["mock", pytest.param("airline", marks=pytest.mark.slow)])
def test_oracle_scores_one_on_other_domains(domain):
    env = envs.Tau2Env(domain=domain, split="base", max_turns=60)
    rewards = {}
    for task_id in load_tasks(domain, "base")["task_id"]:
        task = domain_data(domain).tasks[task_id]
        rewards[task_id] = _run(env, task_id, _oracle_actions_for(task, domain))[1]
    assert rewards and all(r == 1.0 for r in rewards.values()), rewards


def test_envs_stepped_in_threads_stay_independent():
    # The trainer steps envs concurrently in threads; shared snapshot records and the hash memo must hold up.
    from concurrent.futures import ThreadPoolExecutor

    def play(task_id):
        env = envs.Tau2Env(split="base", max_turns=60)  # built in the thread, like a pooled env factory
        return _run(env, task_id, _oracle_actions(domain_data("retail").tasks[task_id]))[1]

    task_ids = ["16", "21", "43", "5", "0", "28", "89", "24"]  # writes, calculate (forked), communicate, none
    with ThreadPoolExecutor(4) as pool:
        assert list(pool.map(play, task_ids)) == [1.0] * len(task_ids)


def test_wrong_write_scores_zero(env):
    task = domain_data("retail").tasks["5"]  # gold: return water bottle 8538875209 to paypal_7644869
    actions = _oracle_actions(task)
    write = next(a for a in actions if a.get("tool_calls") and a["tool_calls"][0]["function"]["name"].startswith("return"))
    args = json.loads(write["tool_calls"][0]["function"]["arguments"])
    write["tool_calls"][0]["function"]["arguments"] = json.dumps({**args, "payment_method_id": "credit_card_0000000"})
    _, reward, terminated, _, info = _run(env, "5", actions)
    assert terminated and reward == 0.0
    assert info["reward_info"]["db_check"]["db_match"] is False


def test_vague_final_answer_on_communicate_task_scores_zero(env):
    task = domain_data("retail").tasks["16"]  # must tell the user the refund total 8276.23
    actions = _oracle_actions(task)
    assert "8276.23" in actions[-1]["content"]
    actions[-1] = {"role": "assistant", "content": "All done, your refund is on its way. ###STOP###"}
    _, reward, _, _, info = _run(env, "16", actions)
    assert reward == 0.0
    assert info["reward_info"]["db_check"]["db_match"] is True
    assert [c["met"] for c in info["reward_info"]["communicate_checks"]] == [False]


def test_final_message_states_communicate_info():
    task = domain_data("retail").tasks["43"]
    assert all(fact in final_message(task) for fact in task.evaluation_criteria.communicate_info)


def _outcome(environment, action):
    try:
        return environment.make_tool_call(action.name, **action.arguments)
    except Exception as exc:  # a few gold actions fail by design; both environments must fail alike
        return f"{type(exc).__name__}: {exc}"


@pytest.mark.parametrize("domain, task_ids", [("retail", ("0", "5", "16", "43")), ("airline", ("17", "23"))])
def test_snapshot_db_matches_stock_tau2_after_writes(domain, task_ids):
    # The copy-on-write DB must end exactly where tau2's own environment does; the hash memo is bypassed.
    stock_constructor = registry.get_env_constructor(domain)
    pristine = stock_constructor().tools.get_db_hash()
    for task_id in task_ids:
        ours, stock = fresh_environment(domain), stock_constructor()
        for action in domain_data(domain).tasks[task_id].evaluation_criteria.actions:
            assert str(_outcome(ours, action)) == str(_outcome(stock, action))
        assert ours.tools.get_db_hash() == stock.tools.get_db_hash() != pristine
        assert ours.get_db_hash() == ours.tools.get_db_hash()  # the memoized hash agrees with a full one
    assert domain_data(domain).pristine_db.model_dump() == stock_constructor().tools.db.model_dump()


def test_two_envs_on_the_same_task_share_nothing():
    first, second = envs.Tau2Env(split="base"), envs.Tau2Env(split="base")
    first.reset(options={"task_id": "43"})
    second.reset(options={"task_id": "43"})
    gold = next(a for a in domain_data("retail").tasks["43"].evaluation_criteria.actions if a.name == "modify_user_address")
    user_id = gold.arguments["user_id"]
    obs, *_ = first.step(_call("modify_user_address", {**gold.arguments, "address1": "1 Test St"}))
    assert "1 Test St" in obs[0]["content"]
    obs, *_ = second.step(_call("get_user_details", {"user_id": user_id}))
    assert "Error" not in obs[0]["content"] and "1 Test St" not in obs[0]["content"]
    assert "1 Test St" not in fresh_environment("retail").tools.db.users[user_id].model_dump_json()
    assert "1 Test St" not in domain_data("retail").pristine_db.users[user_id].model_dump_json()
    first.reset(options={"task_id": "43"})  # nor does one episode leak into the next one of the same env
    obs, *_ = first.step(_call("get_user_details", {"user_id": user_id}))
    assert "1 Test St" not in obs[0]["content"]


# ------------------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "action, fragment",
    [
        (_call("get_order_details", '{"order_id": "#W2378156"'), "not valid JSON"),
        (_call("get_order_details", "[1, 2]"), "must be a JSON object"),
        (_call("no_such_tool", {}), "not found"),
        (_call("get_order_details", {}), "missing 1 required positional argument"),
        (_call("get_order_details", {"order_id": 2378156}), "Error: Order not found"),
        (_call("get_order_details", {"order_id": "#W2378156", "extra": 1}), "unexpected keyword"),
        ({"role": "assistant", "content": "", "tool_calls": []}, "empty message"),
        ({"role": "assistant", "content": None}, "empty message"),
        ({"role": "user", "content": "hi"}, "role must be 'assistant'"),
        (None, "must be a str"),
    ],
)
def test_bad_actions_become_tool_errors(env, action, fragment):
    env.reset(options={"task_id": "0"})
    obs, reward, terminated, truncated, info = env.step(action)
    assert (reward, terminated, truncated) == (0.0, False, False)
    assert info["invalid_actions"] == 1
    assert len(obs) == 1 and obs[0]["role"] == "tool" and fragment in obs[0]["content"]
    obs, *_ = env.step("Could you tell me your name and zip code?")  # the episode goes on
    assert obs[0]["role"] == "user" and "Yusuf Rossi" in obs[0]["content"]


def test_several_tool_calls_in_one_message_all_run(env):
    env.reset(options={"task_id": "0"})
    action = _call("get_order_details", {"order_id": "#W2378156"}, "a")
    action["tool_calls"] += _call("get_product_details", {"product_id": "1656367028"}, "b")["tool_calls"]
    obs, _, _, _, info = env.step(action)
    assert [m["tool_call_id"] for m in obs] == ["a", "b"] and "Error" not in obs[1]["content"]
    assert (info["tool_calls"], info["invalid_actions"]) == (2, 0)


def test_tool_that_never_returns_is_stopped_and_episode_still_grades():
    env = envs.Tau2Env(split="base", tool_timeout_s=0.5)
    env.reset(options={"task_id": "24"})  # no gold actions: the oracle's plan is identify + final message
    start = time.monotonic()
    obs, _, terminated, _, info = env.step(_call("calculate", {"expression": "9**9**9**9"}))
    assert time.monotonic() - start < 5
    assert not terminated and "did not return within 0.5 s" in obs[0]["content"]
    assert info["invalid_actions"] == 1
    obs, *_ = env.step(_call("calculate", {"expression": "(2 + 3) * 4"}))
    assert obs[0]["content"] == "20.0"  # tau2's own formatting, computed in the isolated child
    _, reward, terminated, _, _ = env.step(final_message(domain_data("retail").tasks["24"]))
    assert terminated and reward == 1.0  # the timed-out call is not replayed by the grader


def test_tool_raising_unexpected_exception(env, monkeypatch):
    env.reset(options={"task_id": "0"})

    def broken(**kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(env._environment, "make_tool_call", lambda *a, **k: broken())
    # tau2 turns tool exceptions into "Error: ..." itself; make the failure escape its handling too.
    monkeypatch.setattr(env._environment, "get_response", lambda call: broken())
    obs, _, terminated, _, info = env.step(_call("get_user_details", {"user_id": "yusuf_rossi_9620"}))
    assert not terminated and "RuntimeError: disk on fire" in obs[0]["content"]
    assert info["invalid_actions"] == 1 and info["tool_errors"] == 1


def test_step_after_end_and_before_reset_raise():
    env = envs.Tau2Env(split="base", max_turns=1)
    with pytest.raises(ResetNeeded):
        env.step("hello")
    env.reset(options={"task_id": "0"})
    _, reward, terminated, truncated, info = env.step("hello")
    assert (reward, terminated, truncated, info["termination_reason"]) == (0.0, False, True, "max_turns")
    with pytest.raises(ResetNeeded, match="reset"):
        env.step("hello")


def test_unknown_task_and_domain_fail_naming_them(env):
    with pytest.raises(ValueError, match="'no-such-task'"):
        env.reset(options={"task_id": "no-such-task"})
    with pytest.raises(ValueError, match="'narnia'"):
        envs.Tau2Env(domain="narnia").reset()
    with pytest.raises(ValueError, match="'holdout'"):
        envs.Tau2Env(split="holdout")


# ------------------------------------------------------------------------------------------ user simulators


def test_user_stop_and_transfer_end_the_episode(env):
    env.reset(options={"task_id": "0"})
    obs, reward, terminated, _, info = env.step("Is there anything else I can help you with?")
    assert terminated and "###STOP###" in obs[0]["content"] and info["termination_reason"] == "user_stop"
    assert reward == 0.0  # nothing was exchanged, so the DB does not match the gold one
    env.reset(options={"task_id": "0"})
    _, _, terminated, _, info = env.step("I will transfer you to a human agent now.")
    assert terminated and info["termination_reason"] == "user_transfer"


def test_scripted_user_answers_from_known_info():
    user, task = ScriptedUser(max_turns=3), domain_data("retail").tasks["0"]
    opener = user.reset(task, np.random.default_rng(0))
    assert opener.startswith("Hi! I received my order #W2378156")
    assert user.respond([{"role": "assistant", "content": "x"}] * 2 + [{"role": "assistant", "content": "What is your name?"}]) \
        == "I am Yusuf Rossi in zip code 19122."
    assert "Yes" in user.respond([{"role": "assistant", "content": "Do you confirm?"}] * 2)
    assert "###STOP###" in user.respond([{"role": "assistant", "content": "Tell me more."}] * 2)  # budget spent


def test_openai_user_unreachable_endpoint_fails_fast_and_clearly():
    user = make_user("openai", model="some-model", api_base="http://127.0.0.1:9/v1", max_retries=1,
                     backoff_s=0.01, timeout_s=5)
    start = time.monotonic()
    with pytest.raises(UserSimulatorError, match=r"127\.0\.0\.1:9.*after 2 attempts"):
        user.reset(domain_data("retail").tasks["0"], np.random.default_rng(0))
    assert time.monotonic() - start < 30


@pytest.mark.parametrize("served", ["openai/gpt-oss-120b", "Qwen/Qwen3-32B", "gpt-oss-120b", "hosted_vllm/m"])
def test_openai_user_asks_the_server_for_the_configured_name_verbatim(served):
    import litellm

    from envs.users import OpenAIUser, litellm_route, resolve_endpoint

    api_base = "http://localhost:8001/v1"
    user = OpenAIUser(served, api_base)
    assert user.model == litellm_route(served, "openai") == f"openai/{served}"
    name, provider, _, base = litellm.get_llm_provider(user.model, api_base=api_base)  # what litellm.completion does
    assert (name, provider, base) == (served, "openai", api_base) == tuple(user.endpoint)
    assert user.endpoint == resolve_endpoint(served, "openai", api_base)
    assert user.endpoint.url == "http://localhost:8001/v1/chat/completions"


def test_openai_user_without_provider_takes_a_litellm_route():
    from envs.users import OpenAIUser, resolve_endpoint

    # The old reading of "openai/gpt-oss-120b": a route, whose one prefix litellm strips.
    assert OpenAIUser("openai/gpt-oss-120b", "http://h:1/v1", provider=None).endpoint.served_model == "gpt-oss-120b"
    assert resolve_endpoint("anthropic/claude-x", None).provider == "anthropic"
    assert resolve_endpoint("anthropic/claude-x", None).url is None  # litellm's own endpoint for that provider
    with pytest.raises(ValueError, match="litellm cannot route user model 'Qwen/Qwen3-32B'"):
        OpenAIUser("Qwen/Qwen3-32B", "http://h:1/v1", provider=None)


def test_openai_user_on_openai_itself_takes_litellm_defaults(monkeypatch):
    from envs.users import OpenAIUser

    for name in ("OPENAI_BASE_URL", "OPENAI_API_BASE"):
        monkeypatch.delenv(name, raising=False)
    user = OpenAIUser("gpt-4.1-mini", None)  # no api_base, no api_key: litellm's own (OPENAI_API_KEY)
    assert "api_base" not in user.llm_args and "api_key" not in user.llm_args
    assert user.endpoint.url == "https://api.openai.com/v1/chat/completions"
    assert OpenAIUser("m", "http://h:1/v1").llm_args["api_key"] == "EMPTY"  # a local server takes any key


def test_openai_user_posts_the_served_name_to_the_endpoint_url():
    # A local stand-in for an OpenAI-compatible server records what litellm sends it (no other network).
    import threading
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    seen = []

    class Server(BaseHTTPRequestHandler):
        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            seen.append((self.path, body["model"]))
            reply = json.dumps({"id": "c", "object": "chat.completion", "created": 0, "model": body["model"],
                                "choices": [{"index": 0, "finish_reason": "stop",
                                             "message": {"role": "assistant", "content": "Hi, I need a refund."}}],
                                "usage": {"prompt_tokens": 1, "completion_tokens": 1, "total_tokens": 2}}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(reply)))
            self.end_headers()
            self.wfile.write(reply)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Server)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    api_base = f"http://127.0.0.1:{server.server_address[1]}/v1"
    try:
        for provider, asked in (("openai", "openai/gpt-oss-120b"), (None, "gpt-oss-120b")):
            user = make_user("openai", model="openai/gpt-oss-120b", api_base=api_base, provider=provider,
                             max_retries=0, timeout_s=10)
            assert user.reset(domain_data("retail").tasks["0"], np.random.default_rng(0)) == "Hi, I need a refund."
            assert seen[-1] == ("/v1/chat/completions", asked) and user.endpoint.served_model == asked
            assert user.endpoint.url == f"{api_base}/chat/completions"
    finally:
        server.shutdown()


def test_hf_user_with_tiny_local_checkpoint(tmp_path):
    """The local model plays the user: it is prompted with tau2's scenario and the dialogue with roles flipped (the
    agent's words as the 'user' turn), and its greedy continuation, decoded, is the user's reply."""
    from modeling_sinkmoe import tiny

    path = tiny.build_tiny_checkpoint(tmp_path / "tiny", arch="llama")
    env = envs.Tau2Env(split="base", user="hf", model=str(path), max_new_tokens=8)
    model, tokenizer, real_generate = env.user.model, env.user.tokenizer, env.user.model.generate
    seen = []

    def generate(input_ids, **kwargs):
        output = real_generate(input_ids, **kwargs)
        seen.append((tokenizer.decode(input_ids[0]), tokenizer.decode(output[0, input_ids.shape[1]:],
                                                                         skip_special_tokens=True).strip()))
        return output

    model.generate = generate
    start, _ = env.reset(options={"task_id": "0"})
    obs, *_ = env.step("What is your name?")
    task = domain_data("retail").tasks["0"]
    (_, first), (prompt, reply) = seen
    assert start[1]["content"] == (first or "...") and obs[0]["content"] == (reply or "...")
    assert str(task.user_scenario.instructions.reason_for_call)[:60] in prompt  # tau2's scenario is the system turn
    assert "<|im_start|>user\nWhat is your name?<|im_end|>" in prompt  # the agent speaks as the user of its chat
    assert prompt.endswith("<|im_start|>assistant\n")
    assert envs.Tau2Env(split="base", user="hf", model=str(path), max_new_tokens=8).reset(
        options={"task_id": "0"})[0][1]["content"] == start[1]["content"]  # greedy: the same reply again


def test_user_simulator_failure_raises_and_ends_the_episode():
    class Failing(ScriptedUser):
        def respond(self, dialogue):
            if len(dialogue) > 2:
                raise UserSimulatorError("endpoint down")
            return super().respond(dialogue)

    env = envs.Tau2Env(split="base", user=Failing())
    env.reset(options={"task_id": "0"})
    with pytest.raises(UserSimulatorError, match="endpoint down"):
        env.step("Hello, how can I help?")
    with pytest.raises(ResetNeeded):
        env.step("Hello?")
    assert env.reset(options={"task_id": "0"})[1]["turns"] == 0


def test_make_user_rejects_unknown_kind():
    with pytest.raises(ValueError, match="'robot'"):
        make_user("robot")


# ------------------------------------------------------------------------------------------ reward shaping


def _wrong_write(task_id="5"):
    """The oracle's actions for task 5 with its one write sent to the wrong payment method: tau2 scores 0."""
    actions = _oracle_actions(domain_data("retail").tasks[task_id])
    write = next(a for a in actions if a.get("tool_calls") and a["tool_calls"][0]["function"]["name"].startswith("return"))
    args = json.loads(write["tool_calls"][0]["function"]["arguments"])
    write["tool_calls"][0]["function"]["arguments"] = json.dumps({**args, "payment_method_id": "credit_card_0000000"})
    return actions


def test_action_shaping_credits_matched_gold_actions_and_reports_tau2s_reward():
    shaped = envs.Tau2Env(domain="retail", split="base", max_turns=60, reward_shaping="actions", action_credit=0.5)
    gold = domain_data("retail").tasks["5"].evaluation_criteria.actions
    _, reward, terminated, _, info = _run(shaped, "5", iter(_wrong_write()))
    # Every gold action but the mis-paid return matched, by tau2's own check; tau2's reward stays 0 beside it.
    assert terminated and info["task_reward"] == 0.0 and info["reward_info"]["reward"] == 0.0
    assert (info["gold_actions_matched"], info["gold_actions"]) == (len(gold) - 1, len(gold))
    assert reward == pytest.approx(0.5 * (len(gold) - 1) / len(gold)) and 0.0 < reward < 0.5
    _, reward, _, _, info = _run(shaped, "5", iter(_oracle_actions(domain_data("retail").tasks["5"])))
    assert (reward, info["task_reward"], info["gold_actions_matched"]) == (1.0, 1.0, len(gold))  # a pass stays 1
    plain = envs.Tau2Env(domain="retail", split="base", max_turns=60)
    _, reward, _, _, info = _run(plain, "5", iter(_wrong_write()))
    assert (reward, info["task_reward"]) == (0.0, 0.0)  # no shaping unless asked for


def test_action_shaping_credits_an_episode_cut_at_max_turns():
    # tau2's own grade skips its action check past max steps; the shaping runs it anyway.
    env = envs.Tau2Env(domain="retail", split="base", max_turns=3, reward_shaping="actions")
    actions = _oracle_actions(domain_data("retail").tasks["5"])
    _, reward, terminated, truncated, info = _run(env, "5", iter(actions))
    assert truncated and not terminated and info["task_reward"] == 0.0
    assert info["gold_actions_matched"] >= 1 and reward == pytest.approx(0.5 * info["gold_actions_matched"]
                                                                         / info["gold_actions"])


@pytest.mark.parametrize("kwargs, fragment", [({"reward_shaping": "partial"}, "reward_shaping"),
                                               ({"action_credit": 1.0}, "action_credit")])
def test_bad_shaping_settings_are_refused(kwargs, fragment):
    with pytest.raises(ValueError, match=fragment):
        envs.Tau2Env(domain="retail", **kwargs)
