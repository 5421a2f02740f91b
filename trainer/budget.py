"""The rollout's budget: every bound of a multi-turn episode in one typed, validated object, and the env factory
that hands its turn limit to the env.

`MultiTurnGRPOConfig.rollout_budget` builds it from the config's fields of the same names (their help is there);
the SFT warm start's expert runs use `EXPERT_BUDGET`. It leaves out the update's bounds (`max_packed_tokens`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

TURN_TRUNCATION_MODES = ("end", "continue")
# The env whose registered ids take the budget's turn limit as their own `max_turns`: it then ends a long episode
# with tau2's grade (and partial credit, when shaped), where the rollout's own cut could only score it 0.
TURN_LIMITED_ENTRY_POINT = "envs.tau2_env:Tau2Env"


@dataclass(frozen=True)
class RolloutBudget:
    """The bounds `RolloutWorker` enforces: agent turns, tokens per turn and per episode, what a turn cut by its
    token budget does, and how long and how many env calls may run."""

    max_turns: int = 8
    max_new_tokens_per_turn: int = 256
    max_episode_tokens: int = 4096
    turn_truncation: str = "end"
    env_timeout_s: float | None = 120.0
    env_workers: int = 8

    def __post_init__(self):
        for name in ("max_turns", "max_new_tokens_per_turn", "max_episode_tokens", "env_workers"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.turn_truncation not in TURN_TRUNCATION_MODES:
            raise ValueError(f"turn_truncation must be one of {TURN_TRUNCATION_MODES}, got {self.turn_truncation!r}")
        if self.max_new_tokens_per_turn >= self.max_episode_tokens:
            raise ValueError(
                f"max_new_tokens_per_turn ({self.max_new_tokens_per_turn}) must be below max_episode_tokens "
                f"({self.max_episode_tokens})"
            )

    def env_kwargs(self, env_id: str | None, env_kwargs: dict | None) -> dict:
        """`env_kwargs` with this budget's turn limit for the SinkFlex ids of `TURN_LIMITED_ENTRY_POINT`; a
        `max_turns` of its own there is refused, so one number bounds an episode."""
        from envs import ENV_IDS

        kwargs = dict(env_kwargs or {})
        if ENV_IDS.get(env_id, (None,))[0] != TURN_LIMITED_ENTRY_POINT:
            return kwargs
        if "max_turns" in kwargs:
            raise ValueError(f"env_kwargs sets max_turns ({kwargs['max_turns']}) for {env_id}; set it once, as the "
                             f"rollout budget's max_turns (now {self.max_turns}), which the env receives")
        return {**kwargs, "max_turns": self.max_turns}

    def env_factory(self, env_id: str, env_kwargs: dict | None = None) -> Callable[[], Any]:
        """`gymnasium.make(env_id, **self.env_kwargs(env_id, env_kwargs))` as a zero-argument factory."""
        import gymnasium

        return functools.partial(gymnasium.make, env_id, **self.env_kwargs(env_id, env_kwargs))


EXPERT_BUDGET = RolloutBudget(max_turns=40, max_new_tokens_per_turn=1024, max_episode_tokens=32768)
