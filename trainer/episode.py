"""One episode's token bookkeeping: the only place ids are appended, so mask, logprobs and budget stay in step.

`prompt_ids` is the rendered reset observation; `completion_ids` is everything after it, in order: sampled turns
(mask 1) and observation suffixes, end-of-turn closers and fillers (mask 0). `prompt_ids + completion_ids` is the
exact sequence the trainer scores. This module does not render, generate or talk to an env.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

# Reasons an episode can end. "complete": the env terminated it (agent or user stop, task done); truncations: a
# budget or the env's own limit cut it (reward 0, a real outcome of the policy); failures: the infrastructure broke
# (the user simulator's endpoint, the env, a rendering), so the episode measured nothing: no reward, no loss, counted.
COMPLETE = "complete"
TRUNCATIONS = ("max_turns", "max_episode_tokens", "max_new_tokens_per_turn", "env_truncated")
FAILURES = ("user_error", "env_error", "env_timeout", "malformed_observation", "render_error")
REASONS = (COMPLETE, *TRUNCATIONS, *FAILURES)


class AllEpisodesFailed(RuntimeError):
    """Every episode of a batch ended by an infrastructure fault: there is nothing to train on or score."""


@dataclass
class Episode:
    row: dict[str, Any]
    prompt_ids: list[int] = field(default_factory=list)
    completion_ids: list[int] = field(default_factory=list)
    env_mask: list[int] = field(default_factory=list)
    logprobs: list[float] = field(default_factory=list)
    messages: list[dict] = field(default_factory=list)
    tools: list[dict] | None = None
    turns: int = 0
    reward: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    done: bool = False
    closed: bool = True  # whether the last sampled turn ended with an end-of-turn token
    reason: str | None = None
    error: str | None = None
    graded: bool = False  # the env ended the episode and graded it
    # the text of the last reply when a token budget cut it before it reached the env (not in `messages`, which
    # holds what the env was sent): kept so that a record shows what the policy wrote
    unsent_reply: str | None = None

    def __len__(self) -> int:
        return len(self.prompt_ids) + len(self.completion_ids)

    @property
    def token_ids(self) -> list[int]:
        return self.prompt_ids + self.completion_ids

    @property
    def agent_tokens(self) -> int:
        return sum(self.env_mask)

    @property
    def truncated(self) -> bool:
        return self.reason in TRUNCATIONS

    @property
    def failed(self) -> bool:
        """Ended by an infrastructure fault (`FAILURES`): its reward 0 is not a score."""
        return self.reason in FAILURES

    def add_sampled(self, ids: list[int], logprobs: list[float] | None) -> None:
        self.completion_ids += ids
        self.env_mask += [1] * len(ids)
        self.logprobs += list(logprobs) if logprobs is not None else [0.0] * len(ids)
        self.turns += 1

    def add_context(self, ids: list[int]) -> None:
        self.completion_ids += ids
        self.env_mask += [0] * len(ids)
        self.logprobs += [0.0] * len(ids)

    def finish(self, reason: str, reward: float = 0.0, error: str | None = None, graded: bool = False) -> None:
        """End the episode; a reward that is not a finite number scores 0 and is recorded as an error. `graded`: the
        env ended it and graded it (its last info carries the grade)."""
        if self.done:
            return
        try:
            reward = float(reward)
        except (TypeError, ValueError):
            reward = math.nan
        if not math.isfinite(reward):
            error, reward = error or f"invalid reward {reward!r}", 0.0
        self.done, self.reason, self.reward, self.error, self.graded = True, reason, reward, error, graded
        if not self.completion_ids:
            # TRL scores `completion_ids`; an episode that failed before sampling still needs one (masked) token.
            self.add_context(self.prompt_ids[-1:] or [0])

    @property
    def task_reward(self) -> float:
        """The task's own grade: the env's `info["task_reward"]` when it shapes the reward it returns, else the reward.
        Success rates, evaluation rewards and claims use it; the (possibly shaped) `reward` feeds the advantages."""
        value = self.info.get("task_reward") if self.graded else None
        return float(value) if isinstance(value, int | float) and math.isfinite(value) else self.reward

    def counter(self, name: str, default: float = 0.0) -> float:
        """A counter from the env's last info (tool_calls, invalid_actions, ...), else `default`."""
        value = self.info.get(name, default)
        return float(value) if isinstance(value, (int, float)) else default
