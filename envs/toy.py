"""A tiny tool-use env with the same protocol as ``Tau2Env``, for learning tests of the trainer.

The user asks for a keyword; the agent is rewarded for saying it or for calling the named tool, with
less reward on the second try and partial credit for a near miss, so GRPO groups of a random-init model
have reward variance from the first step. No tau2, no simulator, microseconds per step.
"""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
from gymnasium.error import ResetNeeded

from envs.spaces import AssistantAction, ChatMessages, parse_action, tool_message

_PROMPTS = (
    "Say the word '{keyword}'.",
    "Reply with '{keyword}' or call the {tool} tool.",
    "What is the magic word? It is '{keyword}'.",
    "Answer with one word: {keyword}.",
)
_RETRY = "That is not it. Please say '{keyword}' or call {tool}."
SECOND_TRY_DISCOUNT = 0.5
NEAR_MISS_SCALE = 0.25


def toy_tasks(n: int = 64):
    """``n`` task rows for ``ToyToolEnv`` as a ``datasets.Dataset`` (``task_id`` only; rows are ``reset`` options)."""
    from datasets import Dataset  # imported here: a second of import time that env users may not need

    return Dataset.from_dict({"task_id": [f"toy-{i}" for i in range(n)]})


class ToyToolEnv(gym.Env):
    """Say ``keyword`` or call the tool ``tool_name``; up to ``max_turns`` attempts.

    Task ``toy-<i>`` differs only in the prompt's wording; ``reset`` without a task id samples ``i < num_tasks``.

    Reward on the last step: ``SECOND_TRY_DISCOUNT ** (t - 1)`` for a hit on attempt ``t``, otherwise
    ``NEAR_MISS_SCALE`` times the longest run of the keyword found in any reply over its length.
    """

    metadata = {"render_modes": []}

    # "order" is one token in tokenizers trained on tau2's text (such as modeling_sinkmoe.tiny's), so a tiny
    # model can hit it by emitting a single token.
    def __init__(self, keyword: str = "order", tool_name: str = "lookup", max_turns: int = 2, num_tasks: int = 64):
        if max_turns < 1:
            raise ValueError(f"max_turns must be >= 1, got {max_turns}")
        self.keyword, self.tool_name, self.max_turns, self.num_tasks = keyword.lower(), tool_name, max_turns, num_tasks
        self.observation_space = ChatMessages()
        self.action_space = AssistantAction()
        self._tools = [
            {
                "type": "function",
                "function": {
                    "name": tool_name,
                    "description": "Look up the answer to the user's question.",
                    "parameters": {"type": "object", "properties": {"query": {"type": "string"}}, "required": []},
                },
            }
        ]
        self._done = True
        self._task_id = ""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        index = self._task_index(options["task_id"]) if "task_id" in options else int(self.np_random.integers(self.num_tasks))
        self._task_id = f"toy-{index}"
        self._turns = self._invalid = self._calls = 0
        self._best_overlap = 0.0
        self._done = False
        prompt = _PROMPTS[index % len(_PROMPTS)].format(keyword=self.keyword, tool=self.tool_name)
        observation = [
            {"role": "system", "content": "You are a helpful assistant. Keep your answers short."},
            {"role": "user", "content": prompt},
        ]
        return observation, self._info()

    def step(self, action: Any):
        if self._done:
            raise ResetNeeded("ToyToolEnv: call reset() before step() (the episode is over or never started).")
        self._turns += 1
        parsed = parse_action(action, call_id_prefix=f"call_{self._turns}")
        observation, hit = self._judge(parsed)
        if not hit and self._turns < self.max_turns:
            observation.append({"role": "user", "content": _RETRY.format(keyword=self.keyword, tool=self.tool_name)})
            return observation, 0.0, False, False, self._info()
        self._done = True
        reward = SECOND_TRY_DISCOUNT ** (self._turns - 1) if hit else NEAR_MISS_SCALE * self._best_overlap
        info = self._info()
        info["termination_reason"] = "hit" if hit else "no_hit"
        info["reward_info"] = {"reward": reward, "hit": hit, "attempts": self._turns, "best_overlap": self._best_overlap}
        return observation, float(reward), True, False, info

    def _judge(self, parsed) -> tuple[list[dict], bool]:
        """Tool messages for the action's calls, and whether the action hits the target."""
        observation, texts = [], [parsed.content or ""]
        if parsed.error:
            self._invalid += 1
            observation.append(tool_message(None, "invalid_action", parsed.error))
        hit = False
        for call in parsed.tool_calls:
            self._calls += 1
            if call.error or call.name != self.tool_name:
                self._invalid += 1
                observation.append(tool_message(call.id, call.name, call.error or f"Error: Tool '{call.name}' not found."))
                continue
            hit = True
            observation.append(tool_message(call.id, call.name, f"The answer is '{self.keyword}'."))
        text = " ".join(texts).lower()
        self._best_overlap = max(self._best_overlap, _longest_run(self.keyword, text) / len(self.keyword))
        return observation, hit or self.keyword in text

    def _task_index(self, task_id: Any) -> int:
        prefix, _, number = str(task_id).partition("-")
        if prefix != "toy" or not number.isdigit():
            raise ValueError(f"Unknown toy task id {task_id!r}; expected 'toy-<i>' (i >= 0).")
        return int(number)

    def _info(self) -> dict:
        return {
            "task_id": self._task_id,
            "tools": copy.deepcopy(self._tools),
            "turns": self._turns,
            "tool_calls": self._calls,
            "invalid_actions": self._invalid,
        }


def _longest_run(keyword: str, text: str) -> int:
    """Length of the longest substring of ``keyword`` that occurs in ``text``."""
    best = 0
    for start in range(len(keyword)):
        length = best + 1
        while start + length <= len(keyword) and keyword[start : start + length] in text:
            best, length = length, length + 1
    return best
