"""Rollout worker without a trainer: token-in/token-out, loss mask, budgets, dual control, bad envs and bad models.

The policy is scripted (fixed reply ids per turn), so every expectation is computed independently: the chat
template renders the whole conversation as text, and the sampled ids must sit, verbatim, under mask 1.
"""

import time

import gymnasium as gym
import pytest
from transformers import AutoTokenizer

from envs import ToyToolEnv
from trainer import MultiTurnGRPOConfig
from trainer.metrics import episode_record
from trainer.rendering import ChatRenderer
from trainer.rollout import RolloutWorker

CALL = '<tool_call>\n{"name": "lookup", "arguments": {"query": "capital"}}\n</tool_call><|im_end|>'


class DualControlEnv(gym.Env):
    """A user who answers every text reply and stops after `user_turns` of them; tool calls get a tool result."""

    def __init__(self, user_turns=2, reward=1.0):
        self.user_turns, self.reward = user_turns, reward

    def reset(self, *, seed=None, options=None):
        self.replies = 0
        self.calls = 0
        return [{"role": "system", "content": "Be brief."}, {"role": "user", "content": "Hi, I need help."}], {
            "tools": ToyToolEnv()._tools}

    def step(self, action):
        if action.get("tool_calls"):
            self.calls += 1
            return [{"role": "tool", "name": "lookup", "content": "42"}], 0.0, False, False, {"tool_calls": self.calls}
        self.replies += 1
        if self.replies >= self.user_turns:
            return [{"role": "user", "content": "Thanks! ###STOP###"}], self.reward, True, False, {"tool_calls": self.calls}
        return [{"role": "user", "content": f"And then? ({self.replies})"}], 0.0, False, False, {}


class RaisingEnv(DualControlEnv):
    def step(self, action):
        raise RuntimeError("simulator crashed")


class MalformedEnv(DualControlEnv):
    def step(self, action):
        return {"role": "user", "content": "not a list"}, 0.0, False, False, {}


class NeverEndingEnv(DualControlEnv):
    def step(self, action):
        return [{"role": "user", "content": "go on"}], 0.0, False, False, {}


class HangingEnv(DualControlEnv):
    def step(self, action):
        time.sleep(30)


class ScriptedPolicy:
    """Returns `replies[k]` (text -> ids) for every prompt of the k-th generate call."""

    def __init__(self, tokenizer, replies):
        self.replies = [tokenizer(r, add_special_tokens=False)["input_ids"] for r in replies]
        self.calls, self.prompts = 0, []

    def __call__(self, prompts):
        self.prompts.append([list(p) for p in prompts])
        reply = self.replies[min(self.calls, len(self.replies) - 1)]
        self.calls += 1
        return [list(reply) for _ in prompts], None


@pytest.fixture(scope="module")
def tokenizer(tiny_checkpoint):
    return AutoTokenizer.from_pretrained(tiny_checkpoint())


def make_worker(tokenizer, env_cls, replies, tmp_path, **overrides):
    settings = {"max_turns": 8, "max_new_tokens_per_turn": 64, "max_episode_tokens": 2048, "env_timeout_s": 5.0}
    settings.update(overrides)
    args = MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True, per_device_train_batch_size=2,
                               num_generations=2, **settings)
    renderer = ChatRenderer(tokenizer, [tokenizer.eos_token_id])
    policy = ScriptedPolicy(tokenizer, replies)
    return RolloutWorker(env_cls, renderer, policy, args.rollout_budget), policy


def test_tool_call_then_user_turns_token_in_token_out(tokenizer, tmp_path):
    replies = [CALL, "The answer is 42.<|im_end|>", "Anything else?<|im_end|>"]
    worker, policy = make_worker(tokenizer, DualControlEnv, replies, tmp_path)
    (e,) = worker.run([{"task_id": "t0"}])
    # A text reply without a tool call does not end the episode: the simulated user answers (dual control).
    assert (e.reason, e.reward, e.turns) == ("complete", 1.0, 3)
    assert [m["role"] for m in e.messages] == ["system", "user", "assistant", "tool", "assistant", "user",
                                               "assistant", "user"]
    assert e.messages[2]["tool_calls"][0]["function"] == {"name": "lookup", "arguments": {"query": "capital"}}
    # Each turn's prompt is exactly the previous sequence: nothing is re-tokenized between turns.
    for k in range(1, 3):
        before = policy.prompts[k - 1][0] + policy.replies[k - 1]
        assert policy.prompts[k][0][: len(before)] == before
    assert e.token_ids[: len(policy.prompts[2][0])] == policy.prompts[2][0]
    # Text level: the token sequence decodes to the chat template's rendering of the conversation (final user stop
    # excluded: nothing is generated after it).
    rendered = tokenizer.apply_chat_template(e.messages[:-1], tools=e.tools, tokenize=False)
    assert tokenizer.decode(e.token_ids) == rendered.removesuffix("\n")


def test_loss_mask_covers_exactly_the_sampled_ids(tokenizer, tmp_path):
    replies = [CALL, "The answer is 42.<|im_end|>", "Bye.<|im_end|>"]
    worker, policy = make_worker(tokenizer, DualControlEnv, replies, tmp_path)
    (e,) = worker.run([{"task_id": "t0"}])
    assert len(e.completion_ids) == len(e.env_mask) == len(e.logprobs)
    sampled = [t for t, m in zip(e.completion_ids, e.env_mask, strict=True) if m]
    assert sampled == policy.replies[0] + policy.replies[1] + policy.replies[2]
    # Runs of mask 1 are the three replies, in order; everything between them is context.
    runs, current = [], []
    for t, m in zip(e.completion_ids, e.env_mask, strict=True):
        if m:
            current.append(t)
        elif current:
            runs, current = [*runs, current], []
    runs.append(current)
    assert runs == policy.replies
    context = tokenizer.decode([t for t, m in zip(e.completion_ids, e.env_mask, strict=True) if not m])
    assert "<tool_response>\n42\n</tool_response>" in context and "And then? (1)" in context
    assert "<|im_start|>assistant" in context and "<|im_start|>user" in context  # template tokens are context


def test_turn_budget_and_user_stop_are_told_apart(tokenizer, tmp_path):
    worker, _ = make_worker(tokenizer, NeverEndingEnv, ["ok<|im_end|>"], tmp_path, max_turns=3)
    (e,) = worker.run([{"task_id": "t"}])
    assert (e.reason, e.turns, e.reward, e.truncated) == ("max_turns", 3, 0.0, True)
    worker, _ = make_worker(tokenizer, lambda: DualControlEnv(user_turns=1), ["ok<|im_end|>"], tmp_path)
    (e,) = worker.run([{"task_id": "t"}])
    assert (e.reason, e.truncated) == ("complete", False)


def test_episode_token_budget_bounds_the_sequence(tokenizer, tmp_path):
    worker, _ = make_worker(tokenizer, NeverEndingEnv, ["word " * 20 + "<|im_end|>"], tmp_path,
                            max_turns=50, max_episode_tokens=400, max_new_tokens_per_turn=32)
    (e,) = worker.run([{"task_id": "t"}])
    assert e.reason == "max_episode_tokens" and len(e) <= 400 and e.turns > 1
    # the cut reply's text is kept for the record (it never reached the env), and only what fitted
    cut = e.completion_ids[len(e.completion_ids) - e.env_mask[::-1].index(0):]
    assert e.unsent_reply == tokenizer.decode(cut, skip_special_tokens=True) and cut
    assert ("word " * 20).startswith(e.unsent_reply)
    assert all(m.get("content") != e.unsent_reply for m in e.messages)


def test_model_that_never_emits_eos(tokenizer, tmp_path):
    worker, _ = make_worker(tokenizer, DualControlEnv, ["no end of turn here"], tmp_path)
    (e,) = worker.run([{"task_id": "t"}])
    assert (e.reason, e.reward, e.turns) == ("max_new_tokens_per_turn", 0.0, 1)
    # the cut reply is not in the messages (the env never got it), but the episode's record keeps its text
    assert [m["role"] for m in e.messages] == ["system", "user"]
    assert episode_record(e, 0, "eval", 0)["unsent_reply"] == "no end of turn here"
    # "continue": the turn is closed with an end-of-turn token that carries no loss, and the text is the action.
    worker, _ = make_worker(tokenizer, DualControlEnv, ["no end of turn here"], tmp_path, turn_truncation="continue")
    (e,) = worker.run([{"task_id": "t"}])
    assert (e.reason, e.reward, e.turns) == ("complete", 1.0, 2)
    first = len(worker.renderer.tokenizer("no end of turn here", add_special_tokens=False)["input_ids"])
    assert e.completion_ids[first] == tokenizer.eos_token_id and e.env_mask[first] == 0


def test_unparsable_action_is_sent_as_text(tokenizer, tmp_path):
    worker, _ = make_worker(tokenizer, DualControlEnv, ['<tool_call>\n{"name": broken\n</tool_call><|im_end|>'],
                            tmp_path)
    (e,) = worker.run([{"task_id": "t"}])
    assert e.reason == "complete" and "tool_calls" not in e.messages[2] and "broken" in e.messages[2]["content"]


@pytest.mark.parametrize(("env_cls", "reason"), [(RaisingEnv, "env_error"), (MalformedEnv, "malformed_observation"),
                                                  (HangingEnv, "env_timeout")])
def test_bad_env_ends_the_episode_with_reward_zero(tokenizer, tmp_path, env_cls, reason):
    worker, _ = make_worker(tokenizer, env_cls, ["hi<|im_end|>"], tmp_path, env_timeout_s=0.5)
    start = time.monotonic()
    episodes = worker.run([{"task_id": "a"}, {"task_id": "b"}])
    assert time.monotonic() - start < 10
    assert [(e.reason, e.reward) for e in episodes] == [(reason, 0.0)] * 2
    assert all(e.error for e in episodes) and all(e.completion_ids for e in episodes)
    if reason in ("env_error", "env_timeout"):
        assert worker.pool == []  # broken envs are not reused


def test_reset_failure_and_invalid_reward(tokenizer, tmp_path):
    class BadReset(DualControlEnv):
        def reset(self, **kwargs):
            raise KeyError("no such task")

    worker, _ = make_worker(tokenizer, BadReset, ["hi<|im_end|>"], tmp_path)
    (e,) = worker.run([{"task_id": "missing"}])
    assert e.reason == "env_error" and "no such task" in e.error and e.completion_ids and not any(e.env_mask)
    worker, _ = make_worker(tokenizer, lambda: DualControlEnv(user_turns=1, reward=float("nan")), ["hi<|im_end|>"],
                            tmp_path)
    (e,) = worker.run([{"task_id": "t"}])
    assert e.reward == 0.0 and "invalid reward" in e.error


def test_envs_are_pooled_and_rows_reach_reset(tokenizer, tmp_path):
    seen = []

    class Recording(DualControlEnv):
        def reset(self, *, seed=None, options=None):
            seen.append((id(self), dict(options)))
            return super().reset(seed=seed, options=options)

    worker, _ = make_worker(tokenizer, lambda: Recording(user_turns=1), ["hi<|im_end|>"], tmp_path)
    worker.run([{"task_id": "a", "extra": 1}, {"task_id": "b"}])
    worker.run([{"task_id": "c"}, {"task_id": "d"}])
    assert [o for _, o in seen] == [{"task_id": "a", "extra": 1}, {"task_id": "b"}, {"task_id": "c"}, {"task_id": "d"}]
    assert len({i for i, _ in seen}) == 2  # two envs, reset again for the second batch


def test_tau2_retail_episode_under_a_scripted_policy(tokenizer, tmp_path):
    """The real retail env and scripted user: tool result and user turns are context, the agent's stop ends it."""
    import envs

    row = envs.load_tasks("retail", "train")[0]
    call = ('<tool_call>\n{"name": "find_user_id_by_email", "arguments": {"email": "nobody@example.com"}}\n'
            '</tool_call><|im_end|>')
    replies = [call, "Could you tell me your name and zip code?<|im_end|>", "Goodbye. ###STOP###<|im_end|>"]
    worker, policy = make_worker(tokenizer, lambda: envs.Tau2Env(domain="retail", user="scripted", max_turns=10),
                                 replies, tmp_path, max_episode_tokens=12000)
    (e,) = worker.run([row])
    assert (e.reason, e.turns) == ("complete", 3) and 0.0 <= e.reward <= 1.0
    assert e.info["termination_reason"] and "reward" in e.info["reward_info"]
    assert [m["role"] for m in e.messages][:5] == ["system", "user", "assistant", "tool", "assistant"]
    assert [t for t, m in zip(e.completion_ids, e.env_mask, strict=True) if m] == sum(policy.replies, [])
    context = tokenizer.decode([t for t, m in zip(e.completion_ids, e.env_mask, strict=True) if not m])
    assert e.messages[3]["content"] in context and e.messages[5]["content"] in context  # tool result, user reply
    last = max(i for i, m in enumerate(e.messages) if m["role"] == "assistant")
    rendered = tokenizer.apply_chat_template(e.messages[: last + 1], tools=e.tools, tokenize=False)
    assert tokenizer.decode(e.token_ids) == rendered.removesuffix("\n")


TEMPLATES = {  # name: (TRL's template, special tokens it needs, end-of-turn tokens, tool-call reply, text reply)
    "qwen3": ("qwen3_chat_template", [], ["<|im_end|>"], CALL, "The answer is 42.<|im_end|>"),
    "gpt_oss": ("gptoss_chat_template",
                ["<|start|>", "<|end|>", "<|return|>", "<|call|>", "<|message|>", "<|channel|>", "<|constrain|>"],
                ["<|return|>", "<|call|>"],
                ' to=functions.lookup<|channel|>commentary json<|message|>{"query": "capital"}<|call|>',
                "<|channel|>final<|message|>The answer is 42.<|return|>"),
    "llama3_1": ("llama3_1_chat_template",
                 ["<|begin_of_text|>", "<|start_header_id|>", "<|end_header_id|>", "<|eot_id|>", "<|eom_id|>"],
                 ["<|eot_id|>", "<|eom_id|>"], '{"name": "lookup", "parameters": {"query": "capital"}}<|eot_id|>',
                 "The answer is 42.<|eot_id|>"),
}


def family_episode(tokenizer, tmp_path, family):
    """One scripted episode (a tool call, then two text replies) rendered with a template family's TRL template."""
    import copy

    import trl.chat_template_utils as ctu

    name, specials, ends, call, text = TEMPLATES[family]
    tok = copy.deepcopy(tokenizer)
    tok.add_special_tokens({"additional_special_tokens": specials})
    tok.chat_template = getattr(ctu, name)
    tok.response_template = None  # set for the Qwen2.5 template by earlier renderers; re-derived for this one
    args = MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True, per_device_train_batch_size=2,
                               num_generations=2, max_new_tokens_per_turn=64)
    policy = ScriptedPolicy(tok, [call, text, text])
    renderer = ChatRenderer(tok, tok.convert_tokens_to_ids(ends))
    worker = RolloutWorker(DualControlEnv, renderer, policy, args.rollout_budget)
    (e,) = worker.run([{"task_id": "t"}])
    return e, tok, renderer, policy


@pytest.mark.parametrize("family", sorted(TEMPLATES))
def test_other_template_families(tokenizer, tmp_path, family):
    """Tool-call parsing and observation suffixes with TRL's Qwen3, gpt-oss and Llama 3.1 templates (gpt-oss closes
    earlier turns with <|end|> where the policy samples <|return|>; the sampled token stays)."""
    e, tok, _, policy = family_episode(tokenizer, tmp_path, family)
    assert (e.reason, e.turns, e.error) == ("complete", 3, None)
    assert e.messages[2]["tool_calls"][0]["function"] == {"name": "lookup", "arguments": {"query": "capital"}}
    assert e.messages[4]["content"] == "The answer is 42."
    assert [t for t, m in zip(e.completion_ids, e.env_mask, strict=True) if m] == sum(policy.replies, [])
    context = tok.decode([t for t, m in zip(e.completion_ids, e.env_mask, strict=True) if not m])
    assert "42" in context and "And then? (1)" in context


@pytest.mark.parametrize("family", sorted(TEMPLATES))
def test_replies_parse_as_with_the_whole_episode_as_prefix(tokenizer, tmp_path, family):
    """The renderer hands the parser only the prefix's open turn; every sampled turn parses as TRL's parser does
    given the whole episode before it."""
    from trl.chat_template_utils import parse_response

    e, tok, renderer, _ = family_episode(tokenizer, tmp_path, family)
    tokens, sampled = e.token_ids, [0] * len(e.prompt_ids) + e.env_mask
    starts = [i for i, m in enumerate(sampled) if m and not sampled[i - 1]]
    assert len(starts) == 3
    for start in starts:
        end = next((i for i in range(start, len(tokens)) if not sampled[i]), len(tokens))
        ids, prefix = tokens[start:end], tokens[:start]
        assert renderer.parse(ids, prefix, e.tools) == {
            "role": "assistant", **parse_response(tok, ids, prefix=prefix, tools=e.tools or None)}, (family, start)


OBSERVATIONS = [  # first roles and contents that meet the cut after the closer differently
    [{"role": "tool", "name": "lookup", "tool_call_id": "c1", "content": "Paris"}],
    [{"role": "tool", "name": "lookup", "tool_call_id": "c2", "content": "\n  café — ✓ {\"a\": [1, 2]}\n\n"}],
    [{"role": "tool", "name": "lookup", "tool_call_id": "c3", "content": ""},
     {"role": "tool", "name": "other", "tool_call_id": "c4", "content": " two results "}],
    [{"role": "user", "content": "Thanks!\n\n"}],
    [{"role": "user", "content": " leading space, then a tab\t"}],
    [{"role": "user", "content": "first"}, {"role": "user", "content": "second"}],
]
TOOLS = [{"type": "function", "function": {"name": n, "description": f"{n} something", "parameters": {
    "type": "object", "properties": {"query": {"type": "string"}}, "required": ["query"]}}} for n in ("lookup", "other")]


def whole_rendering_suffix(tok, renderer, messages, tools):
    """The definition, rendered whole: the ids after the stub assistant's closer in `[stub user, stub, *messages]`."""
    names = [m["name"] for m in messages if m["role"] == "tool"]
    stub = {"role": "assistant", "content": "" if names else "stub"}
    if names:
        stub["tool_calls"] = [{"type": "function", "function": {"name": n, "arguments": {}}} for n in names]

    def ids(chat, generation_prompt):
        return list(tok.apply_chat_template(chat, tools=tools, chat_template=renderer.chat_template, tokenize=True,
                                            return_dict=False, add_generation_prompt=generation_prompt))

    user = {"role": "user", "content": "stub"}
    close = max(i for i, t in enumerate(ids([user, stub], False)) if t in renderer.end_of_turn_ids)
    full = ids([user, stub, *messages], True)
    return full[close], full[close + 1 :]


@pytest.mark.parametrize("family", ["qwen2_5", *sorted(TEMPLATES)])
def test_observation_suffixes_are_the_whole_renderings_and_skip_tokenizing_the_tools(tokenizer, tmp_path, family):
    """Each observation twice: the first time checked against the whole rendering, then tokenized after the
    closer alone. Both times the ids are the whole rendering's (the reference above), and every family here takes
    the shortcut."""
    if family == "qwen2_5":  # the tiny checkpoint's own template
        tok, renderer = tokenizer, ChatRenderer(tokenizer, [tokenizer.eos_token_id])
    else:
        _, tok, renderer, _ = family_episode(tokenizer, tmp_path, family)
        renderer = ChatRenderer(tok, renderer.end_of_turn_ids)  # a fresh one: nothing checked yet
    # Llama 3.1's template renders one tool call a turn
    observations = [o for o in OBSERVATIONS if family != "llama3_1" or sum(m["role"] == "tool" for m in o) < 2]
    for messages in observations * 2:
        assert renderer.observation_ids(messages, TOOLS) == whole_rendering_suffix(tok, renderer, messages, TOOLS)
    assert renderer._closers and all(isinstance(c, str) for c in renderer._closers.values()), renderer._closers


def test_a_closer_that_strips_what_follows_it_gets_the_whole_rendering(tokenizer):
    """With `rstrip` on the closer, the newline after it is part of the token in the whole text but not in the text
    after it alone: the check fails and every observation is tokenized whole, with the right ids."""
    import copy

    from tokenizers import AddedToken

    tok = copy.deepcopy(tokenizer)
    tok.add_special_tokens({"additional_special_tokens": [AddedToken("<|im_end|>", rstrip=True, special=True)]})
    renderer = ChatRenderer(tok, [tok.convert_tokens_to_ids("<|im_end|>")])
    for messages in OBSERVATIONS * 2:
        assert renderer.observation_ids(messages, TOOLS) == whole_rendering_suffix(tok, renderer, messages, TOOLS)
    assert renderer._closers and not any(renderer._closers.values())


def test_sampling_logprobs_line_up_with_the_tokens(tokenizer, tmp_path):
    """With vLLM the generate call returns per-token logprobs: they follow the sampled ids, 0.0 under context."""
    worker, policy = make_worker(tokenizer, DualControlEnv, ["Hi there.<|im_end|>"], tmp_path)
    scripted = worker.generate

    def with_logprobs(prompts):
        ids, _ = scripted(prompts)
        return ids, [[-0.5 - i for i in range(len(x))] for x in ids]

    worker.generate = with_logprobs
    (e,) = worker.run([{"task_id": "t"}])
    n = len(policy.replies[0])
    sampled = [lp for lp, m in zip(e.logprobs, e.env_mask, strict=True) if m]
    assert sampled == [-0.5 - i for i in range(n)] * 2
    assert all(lp == 0.0 for lp, m in zip(e.logprobs, e.env_mask, strict=True) if not m)


def test_a_tau2_env_ends_an_episode_at_the_budgets_turn_limit_and_grades_it(tokenizer):
    """The env receives the budget's max_turns: an expert cut short ends with reason max_turns (as the budget's own
    cut would) but graded by the env, here with partial credit for the gold actions it reached."""
    import envs
    from envs.tasks import get_task
    from trainer.budget import RolloutBudget
    from trainer.expert import record_expert_episodes

    budget = RolloutBudget(max_turns=3, max_new_tokens_per_turn=1024, max_episode_tokens=32768)
    factory = budget.env_factory("SinkFlex/Tau2Retail-v0", {"user": "scripted", "reward_shaping": "actions"})
    solved, (e,) = record_expert_episodes(factory, ChatRenderer(tokenizer, [tokenizer.eos_token_id]),
                                          [{"task_id": "66"}], lambda row: envs.OracleAgent(get_task("retail", "66")),
                                          budget)
    assert not solved and (e.reason, e.turns, e.task_reward) == ("max_turns", 3, 0.0)
    assert 0.0 < e.reward < 0.5 and e.info["gold_actions_matched"] >= 1


def test_a_reply_in_a_think_block_the_prompt_opened_parses_as_with_the_whole_prompt(tokenizer):
    """TRL's Qwen3.5 thinking template opens `<think>` in the generation prompt, so the parser needs the prefix to
    find the reasoning: the open turn alone gives what the whole multi-turn prompt gives."""
    import copy

    import trl.chat_template_utils as ctu
    from trl.chat_template_utils import parse_response

    tok = copy.deepcopy(tokenizer)
    tok.chat_template, tok.response_template = ctu.qwen3_5_think_chat_template, None
    renderer = ChatRenderer(tok, tok.convert_tokens_to_ids(["<|im_end|>"]))
    tools = [{"type": "function", "function": {"name": "lookup", "description": "Look a query up.", "parameters": {
        "type": "object", "properties": {"query": {"type": "string"}}, "required": ["query"]}}}]
    history = [{"role": "user", "content": "What is the capital?"},
               {"role": "assistant", "content": "Paris, I think."}, {"role": "user", "content": "Check it."}]
    prefix = renderer.prompt_ids(history, tools)
    for reply in ("I should look.\n</think>\n\n<tool_call>\n<function=lookup>\n<parameter=query>\ncapital\n"
                  "</parameter>\n</function>\n</tool_call><|im_end|>", "Sure.\n</think>\n\nIt is Paris.<|im_end|>"):
        ids = tok(reply)["input_ids"]
        whole = {"role": "assistant", **parse_response(tok, ids, prefix=prefix, tools=tools)}
        assert whole["reasoning_content"] in ("I should look.", "Sure.")
        assert renderer.parse(ids, prefix, tools) == whole
