"""Expert episodes for the SFT warm start, recorded by the rollout worker itself, so SFT sees RL's token stream.

`ExpertGenerate` stands in for the model's generate: for every live episode it returns the chat template's
rendering of an expert agent's next action (e.g. `envs.OracleAgent`), ids through the end-of-turn token. The
`RolloutWorker` then appends those ids as sampled (loss mask 1) and the observations as context (mask 0), exactly
as it does in a GRPO rollout, so the SFT sequence and mask equal what the worker would record had the policy
sampled those turns. It does not train; `recipes/sft_warmstart.py` hands the rows to TRL's `SFTTrainer`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from trainer.budget import EXPERT_BUDGET, RolloutBudget
from trainer.episode import COMPLETE, Episode
from trainer.rendering import ChatRenderer, RenderError
from trainer.rollout import RolloutWorker


class ExpertError(ValueError):
    """No usable expert episode: unknown tasks, none solved, or a rendering that breaks the token stream."""


class ExpertGenerate:
    """A `GenerateFn` that replays `make_agent(row).act()` for each live episode of `worker` (set `.worker`)."""

    def __init__(self, renderer: ChatRenderer, make_agent: Callable[[dict], Any]):
        self.renderer, self.make_agent = renderer, make_agent
        self.worker: RolloutWorker | None = None
        self.agents: dict[int, Any] = {}

    def __call__(self, prompts: list[list[int]]) -> tuple[list[list[int]], None]:
        replies = []
        for e in self.worker.live:
            agent = self.agents.setdefault(id(e), self.make_agent(e.row))
            action = agent.act()
            ids = self.renderer.assistant_ids(action, e.tools)
            self._check_round_trip(action, ids, e)
            replies.append(ids)
        # Filler prompts (other ranks have more live episodes) get a bare end-of-turn token; it is discarded.
        return replies + [self.renderer.end_of_turn_ids[:1]] * (len(prompts) - len(replies)), None

    def _check_round_trip(self, action: dict, ids: list[int], e: Episode) -> None:
        """The env must receive the expert's action back from its ids, as it would from sampled ones."""
        try:
            parsed = self.renderer.parse(ids, prefix=e.token_ids, tools=e.tools)
        except Exception as exc:  # noqa: BLE001 - e.g. no response schema for this template: no tool call parses
            raise RenderError(f"task {e.row.get('task_id')!r}: the expert action cannot be parsed back from its ids "
                              f"({exc})") from exc
        want = [(c["function"]["name"], _arguments(c)) for c in action.get("tool_calls") or []]
        got = [(c["function"]["name"], _arguments(c)) for c in parsed.get("tool_calls") or []]
        if got != want or (not want and (parsed.get("content") or "") != (action.get("content") or "")):
            raise RenderError(f"task {e.row.get('task_id')!r}: the expert action does not parse back from its ids "
                              f"(sent {action!r}, parsed {parsed!r})")


def _arguments(call: dict):
    args = call["function"].get("arguments")
    return json.loads(args) if isinstance(args, str) else args


def record_expert_episodes(env_factory: Callable[[], Any], renderer: ChatRenderer, rows: list[dict],
                           make_agent: Callable[[dict], Any], budget: RolloutBudget = EXPERT_BUDGET,
                           ) -> tuple[list[Episode], list[Episode]]:
    """Run the expert on every row: `(solved, unsolved)` episodes; solved = complete with reward 1.

    A rendering problem (the template cannot carry the expert's turns token for token) raises `ExpertError`.
    """
    policy = ExpertGenerate(renderer, make_agent)
    worker = RolloutWorker(env_factory, renderer, policy, budget)
    policy.worker = worker
    try:
        episodes = worker.run(rows)
    except RenderError as e:
        raise ExpertError(str(e)) from e
    for e in episodes:
        if e.reason == "render_error":
            raise ExpertError(f"task {e.row.get('task_id')!r}: {e.error}")
    ok = [e.reason == COMPLETE and e.reward >= 1.0 for e in episodes]
    return [e for e, s in zip(episodes, ok, strict=True) if s], [e for e, s in zip(episodes, ok, strict=True) if not s]


def sft_row(e: Episode) -> dict[str, Any]:
    """One SFT example: the episode's ids with `assistant_masks` = 1 on exactly the expert's (sampled) ids."""
    return {"input_ids": e.token_ids, "assistant_masks": [0] * len(e.prompt_ids) + list(e.env_mask),
            "task_id": str(e.row.get("task_id")), "turns": e.turns}
