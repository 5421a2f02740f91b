"""The rollout worker: runs one batch of episodes against pooled Gymnasium envs, one batched generate per turn.

Per turn: every live episode's token ids go to one generate call; each reply is appended as sampled ids (never
re-tokenized), parsed into an action, and stepped in its env (concurrently, with a timeout); each observation is
appended as rendered suffix ids. Budgets (turns, tokens per turn, tokens per episode) end episodes. Every process
makes the same number of generate calls with the same number of prompts (the largest live count over processes,
filled with a throwaway prompt), since vLLM server mode slices results by rank and DDP/FSDP/ZeRO-3 forwards are
collective. Anything an env or the model does wrong ends that episode with reward 0 and a reason; it never raises.
This module does not compute rewards' advantages, losses or metrics.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import torch

from trainer.budget import RolloutBudget
from trainer.episode import COMPLETE, FAILURES, Episode
from trainer.rendering import ChatRenderer

logger = logging.getLogger(__name__)

GenerateFn = Callable[[list[list[int]]], tuple[list[list[int]], list[list[float]] | None]]
OBSERVATION_ROLES = ("system", "user", "tool")


def observation_error(observation: Any) -> str | None:
    """Why `observation` is not a list of chat messages (None if it is one)."""
    if not isinstance(observation, list):
        return f"observation is a {type(observation).__name__}, not a list of messages"
    for m in observation:
        if not isinstance(m, dict) or m.get("role") not in OBSERVATION_ROLES or not isinstance(m.get("content"), str):
            return f"malformed message {str(m)[:200]!r}"
    return None


def call_all(calls: list[Callable[[], Any]], timeout: float | None, workers: int) -> list[tuple[str, Any]]:
    """Run `calls` in daemon threads, `workers` at a time: `("ok", value) | ("error", exc) | ("timeout", None)`.

    Daemon threads, not an executor: a call that never returns must not block interpreter exit either.
    """
    results: list[tuple[str, Any]] = [("timeout", None)] * len(calls)

    def run(i: int, fn: Callable[[], Any]) -> None:
        try:
            results[i] = ("ok", fn())
        except Exception as exc:  # noqa: BLE001 - any env failure ends only its episode
            results[i] = ("error", exc)

    for start in range(0, len(calls), workers):
        threads = [threading.Thread(target=run, args=(i, calls[i]), daemon=True)
                   for i in range(start, min(start + workers, len(calls)))]
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in threads:
            t.start()
        for t in threads:
            t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))
    return results


def failure_reason(status: str, value: Any) -> str:
    """The reason of an episode whose env call failed: the exception's own `episode_reason` if it names one of
    `FAILURES` (e.g. `user_error` for `envs.users.UserSimulatorError`), else `env_error` / `env_timeout`."""
    reason = getattr(value, "episode_reason", None) if status == "error" else None
    return reason if reason in FAILURES else f"env_{status}"


class RolloutWorker:
    """Owns the env pool and the agent loop. `generate` is the trainer's batched single-turn generate."""

    def __init__(self, env_factory: Callable[[], Any], renderer: ChatRenderer, generate: GenerateFn,
                 budget: RolloutBudget, seed: int = 0, accelerator=None, first_env: Any = None):
        if not isinstance(budget, RolloutBudget):
            raise TypeError(f"RolloutWorker takes a RolloutBudget (e.g. MultiTurnGRPOConfig.rollout_budget), got "
                            f"{type(budget).__name__}")
        self.env_factory, self.renderer, self.generate, self.budget = env_factory, renderer, generate, budget
        self.accelerator = accelerator
        self.pool: list[Any] = [first_env] if first_env is not None else []
        self.live: list[Episode] = []  # the episodes of the generate call in flight (an expert policy reads them)
        self.generate_calls = 0  # per process; equal on every process by construction (tests check it)
        self.padded_prompts = 0
        self._timeout = budget.env_timeout_s
        self._seed = seed * 1_000_003 + (accelerator.process_index if accelerator else 0) * 7919

    def run(self, rows: list[dict[str, Any]]) -> list[Episode]:
        reset_caches = getattr(self.generate, "reset", None)  # KV caches are valid for one batch (fixed weights)
        if reset_caches is not None:
            reset_caches()
        try:
            return self._run(rows)
        finally:
            if reset_caches is not None:
                reset_caches()

    def _run(self, rows: list[dict[str, Any]]) -> list[Episode]:
        episodes = [Episode(row=dict(row)) for row in rows]
        while len(self.pool) < len(rows):
            self.pool.append(self.env_factory())
        envs = self.pool[: len(rows)]
        self._timeout = self._env_time_limit(envs[0]) if envs else self.budget.env_timeout_s
        self._reset(episodes, envs)
        while (n := self.global_max(sum(not e.done for e in episodes))) > 0:
            live = [(e, env) for e, env in zip(episodes, envs, strict=True) if not e.done]
            actions = self._sample_turn([e for e, _ in live], n, episodes)
            self._step([(e, env, a) for (e, env), a in zip(live, actions, strict=True) if not e.done])
        broken = {id(env) for e, env in zip(episodes, envs, strict=True) if e.reason in ("env_timeout", "env_error")}
        self.pool = [env for env in self.pool if id(env) not in broken]  # replaced by fresh ones next batch
        for e in episodes:
            if e.failed:  # one line per lost episode; episodes.jsonl has the whole error
                logger.warning("episode of task %s ended by %s: %s", e.row.get("task_id"), e.reason, e.error)
        return episodes

    def _env_time_limit(self, env: Any) -> float | None:
        """`env_timeout_s` plus the time the env says its user simulator may take (`user_time_limit_s`, e.g. an
        endpoint's timeout times its attempts): a slow but bounded user call fails by its own error, not here."""
        user_limit = getattr(getattr(env, "unwrapped", env), "user_time_limit_s", None)
        if self.budget.env_timeout_s is None or not isinstance(user_limit, int | float):
            return self.budget.env_timeout_s
        return self.budget.env_timeout_s + user_limit

    def global_max(self, n: int) -> int:
        """`n`'s maximum over processes (every process calls it at the same point)."""
        if self.accelerator is None or self.accelerator.num_processes == 1:
            return n
        return int(self.accelerator.gather(torch.tensor([n], device=self.accelerator.device)).max().item())

    def _reset(self, episodes: list[Episode], envs: list[Any]) -> None:
        calls = []
        for e, env in zip(episodes, envs, strict=True):
            self._seed += 1
            calls.append(lambda env=env, e=e, seed=self._seed: env.reset(seed=seed, options=e.row))
        for e, (status, value) in zip(episodes, call_all(calls, self._timeout, self.budget.env_workers), strict=True):
            if status != "ok":
                e.prompt_ids = self.renderer.end_of_turn_ids[:1]
                e.finish(failure_reason(status, value), error=f"reset: {value!r}")
                continue
            observation, info = value if isinstance(value, tuple) and len(value) == 2 else (value, {})
            e.info = info if isinstance(info, dict) else {}
            e.tools = e.info.get("tools")
            if (problem := observation_error(observation)) is not None:
                e.prompt_ids = self.renderer.end_of_turn_ids[:1]
                e.finish("malformed_observation", error=f"reset: {problem}")
                continue
            e.messages = list(observation)
            try:
                e.prompt_ids = self.renderer.prompt_ids(e.messages, e.tools)
            except Exception as exc:  # noqa: BLE001 - e.g. tool schemas the template cannot render
                e.prompt_ids = self.renderer.end_of_turn_ids[:1]
                e.finish("render_error", error=f"reset: {exc!r}")
                continue
            if len(e) >= self.budget.max_episode_tokens:
                e.finish("max_episode_tokens", error="the reset observation alone fills the token budget")

    def _sample_turn(self, live: list[Episode], n: int, episodes: list[Episode]) -> list[dict | None]:
        """One generate call for `live` padded to `n` prompts; returns each episode's action (None if it ended)."""
        # A process with no episode of its own (e.g. a dynamic-sampling round it has nothing to redo) still joins.
        filler = min((e.prompt_ids for e in episodes), key=len, default=self.renderer.end_of_turn_ids[:1])
        prompts = [e.token_ids for e in live] + [filler] * (n - len(live))
        self.generate_calls += 1
        self.padded_prompts += n - len(live)
        self.live = live
        ids, logprobs = self.generate(prompts)
        return [self._take_reply(e, list(ids[i]), None if logprobs is None else list(logprobs[i]))
                for i, e in enumerate(live)]

    def _take_reply(self, e: Episode, ids: list[int], logprobs: list[float] | None) -> dict | None:
        prefix = e.token_ids
        room = self.budget.max_episode_tokens - len(e)
        if len(ids) > room:
            e.add_sampled(ids[:room], None if logprobs is None else logprobs[:room])
            e.unsent_reply = self.renderer.tokenizer.decode(ids[:room], skip_special_tokens=True)
            e.finish("max_episode_tokens")
            return None
        e.add_sampled(ids, logprobs)
        e.closed = bool(ids) and ids[-1] in self.renderer.end_of_turn_ids
        if not e.closed and self.budget.turn_truncation == "end":
            e.unsent_reply = self.renderer.tokenizer.decode(ids, skip_special_tokens=True)
            e.finish("max_new_tokens_per_turn")
            return None
        try:
            action = self.renderer.parse(ids, prefix=prefix, tools=e.tools)
        except Exception as exc:  # noqa: BLE001 - a reply the parser chokes on is sent as plain text
            logger.debug("parse_response failed (%r); sending the decoded text", exc)
            action = {"role": "assistant", "content": self.renderer.tokenizer.decode(ids, skip_special_tokens=True)}
        e.messages.append(action)
        return action

    def _step(self, batch: list[tuple[Episode, Any, dict]]) -> None:
        calls = [lambda env=env, a=a: env.step(a) for _, env, a in batch]
        results = call_all(calls, self._timeout, self.budget.env_workers)
        for (e, _, _), (status, value) in zip(batch, results, strict=True):
            if status != "ok":
                e.finish(failure_reason(status, value), error=f"step: {value!r}")
            elif not (isinstance(value, tuple) and len(value) == 5):
                e.finish("malformed_observation", error=f"step returned {str(value)[:200]!r}")
            else:
                self._take_observation(e, *value)

    def _take_observation(self, e: Episode, observation, reward, terminated, truncated, info) -> None:
        e.info = info if isinstance(info, dict) else {}
        if (problem := observation_error(observation)) is not None:
            e.finish("malformed_observation", error=f"step: {problem}")
            return
        e.messages += observation
        if terminated or truncated:
            # an env handed the budget's turn limit truncates there: the budget's reason, the env's grade
            at_limit = truncated and e.turns >= self.budget.max_turns
            e.finish(COMPLETE if terminated else "max_turns" if at_limit else "env_truncated", reward, graded=True)
            return
        if e.turns >= self.budget.max_turns:
            e.finish("max_turns")
            return
        try:
            end_of_turn, suffix = self.renderer.observation_ids(observation, e.tools)
        except Exception as exc:  # noqa: BLE001 - RenderError or a template exception ends only this episode
            e.finish("render_error", error=repr(exc))
            return
        closer = [] if e.closed else [end_of_turn]
        if len(e) + len(closer) + len(suffix) + 1 > self.budget.max_episode_tokens:
            e.finish("max_episode_tokens")
            return
        e.add_context(closer + suffix)
