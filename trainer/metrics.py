"""Episode metrics (gathered over processes) and the episode JSONL log.

Names logged per generation batch (TRL prefixes `eval_` in evaluation):
- `episode/reward_mean`, `episode/reward_std` (the reward the advantages are computed from, shaped if the env
  shapes it), `episode/task_reward_mean`, `episode/task_reward_se` (the task's own grade, `Episode.task_reward`:
  tau2's binary reward), `episode/success_rate` (of the task reward) over the episodes that did not fail (an
  infrastructure fault, `episode.FAILURES`, is no score), `episode/failed_ratio`, `episode/truncated_ratio`,
  `episode/termination/<reason>` (fraction of episodes, for every reason in `episode.REASONS`);
- `episode/turns_mean`, `episode/tool_calls_mean`, `episode/invalid_actions_mean` (env counters when the env
  reports them, else counted from the parsed actions / 0);
- `tokens/agent_mean` (sampled, loss-carrying), `tokens/context_mean` (prompt + observations + template);
- `user/calls_mean`, `user/prompt_tokens_mean`, `user/completion_tokens_mean`: the user simulator's calls and tokens
  per episode (the env's `user_*` counters; an endpoint's own usage figures), what an LLM user costs;
- the paper's traces: `traces/val_reward_mean@1` (eval batches, task reward), `traces/train_score_proxy` (training
  batch mean of the reward the advantages are computed from) and `traces/trajectory_reward_proxy` (rolling mean of
  the task rewards of the last `reward_window` training episodes).
Timing (`time/rollout_s`, `time/update_s`) is measured by the trainer. This module does not talk to TRL.
"""

from __future__ import annotations

import json
from collections import Counter, deque
from pathlib import Path
from typing import Any

import torch

from trainer.episode import REASONS, Episode

USER_USAGE = ("calls", "prompt_tokens", "completion_tokens")  # the env's `user_<name>` counters


def tool_calls(e: Episode) -> list[dict]:
    return [c for m in e.messages if m.get("role") == "assistant" for c in (m.get("tool_calls") or [])]


def episode_numbers(e: Episode, success_threshold: float) -> list[float]:
    calls = e.counter("tool_calls", default=float(len(tool_calls(e))))
    return [e.reward, e.task_reward, float(e.task_reward >= success_threshold), float(e.truncated), float(e.turns), calls,
            e.counter("invalid_actions"), float(e.agent_tokens), float(len(e) - e.agent_tokens), float(e.failed),
            *(e.counter(f"user_{k}") for k in USER_USAGE)]


def standard_error(values: list[float]) -> float:
    """The standard error of the mean of `values` (sample std / sqrt(n)); NaN below two values."""
    n = len(values)
    if n < 2:
        return float("nan")
    mean = sum(values) / n
    return (sum((v - mean) ** 2 for v in values) / (n - 1) / n) ** 0.5


def user_usage(e: Episode) -> dict[str, int]:
    """The user simulator's calls and tokens in this episode, as far as the env's last info counted them."""
    return {k: int(e.counter(f"user_{k}")) for k in USER_USAGE}


def episode_record(e: Episode, step: int, mode: str, process_index: int) -> dict[str, Any]:
    """One JSONL line: the whole episode (messages with tool calls), its reward breakdown and why it ended."""
    return {
        "step": step, "mode": mode, "process_index": process_index, "row": e.row, "reward": e.reward,
        "task_reward": e.task_reward,
        "termination_reason": e.reason, "env_termination_reason": e.info.get("termination_reason"),
        "error": e.error, "turns": e.turns, "tool_calls": tool_calls(e), "reward_info": e.info.get("reward_info"),
        "invalid_actions": e.info.get("invalid_actions"), "prompt_tokens": len(e.prompt_ids),
        "agent_tokens": e.agent_tokens, "context_tokens": len(e) - e.agent_tokens, "user_usage": user_usage(e),
        "messages": e.messages, "unsent_reply": e.unsent_reply,
    }


class EpisodeMetrics:
    """Turns a batch of (process-local) episodes into global scalar metrics; keeps the rolling reward window."""

    NUMBERS = ("reward", "task_reward", "success", "truncated", "turns", "tool_calls", "invalid_actions", "agent", "context", "failed",
               *(f"user_{k}" for k in USER_USAGE))

    def __init__(self, accelerator, success_threshold: float, reward_window: int):
        self.accelerator, self.success_threshold = accelerator, success_threshold
        self.window: deque[float] = deque(maxlen=reward_window)
        self.last_task_rewards: list[float] = []  # the scored episodes of the last batch, over every process

    def compute(self, episodes: list[Episode], mode: str) -> dict[str, float]:
        local = torch.tensor([episode_numbers(e, self.success_threshold) for e in episodes], dtype=torch.float64)
        table = self.accelerator.gather(local.to(self.accelerator.device)).cpu()
        col = dict(zip(self.NUMBERS, table.T, strict=True))
        scored = col["failed"] == 0
        reward, task, n = col["reward"][scored], col["task_reward"][scored], len(col["reward"])
        self.last_task_rewards = task.tolist()
        nan = float("nan")  # a batch with no scored episode has no reward (the trainer then stops)
        out = {
            "episode/reward_mean": reward.mean().item() if reward.numel() else nan,
            "episode/reward_std": reward.std().item() if reward.numel() > 1 else 0.0,
            "episode/task_reward_mean": task.mean().item() if task.numel() else nan,
            "episode/task_reward_se": standard_error(self.last_task_rewards),
            "episode/success_rate": col["success"][scored].mean().item() if reward.numel() else nan,
            "episode/failed_ratio": col["failed"].mean().item(),
            "episode/truncated_ratio": col["truncated"].mean().item(),
            "episode/turns_mean": col["turns"].mean().item(),
            "episode/tool_calls_mean": col["tool_calls"].mean().item(),
            "episode/invalid_actions_mean": col["invalid_actions"].mean().item(),
            "tokens/agent_mean": col["agent"].mean().item(),
            "tokens/context_mean": col["context"].mean().item(),
            **{f"user/{k}_mean": col[f"user_{k}"].mean().item() for k in USER_USAGE},
        }
        # Every reason every time (zeros included), so averages over several steps at a log stay fractions.
        reasons = Counter(self._gather_objects([e.reason for e in episodes]))
        out.update({f"episode/termination/{r}": reasons.get(r, 0) / n for r in REASONS})
        if mode == "train":
            self.window.extend(self.last_task_rewards)
            out["traces/train_score_proxy"] = out["episode/reward_mean"]
            out["traces/trajectory_reward_proxy"] = sum(self.window) / len(self.window) if self.window else nan
        else:
            out["traces/val_reward_mean@1"] = out["episode/task_reward_mean"]
        return out

    def _gather_objects(self, values: list) -> list:
        if self.accelerator.num_processes == 1:
            return list(values)
        from accelerate.utils import gather_object

        return gather_object(values)

    def write_jsonl(self, path: Path, episodes: list[Episode], step: int, mode: str) -> None:
        """Gather every process's episodes and append them to `path` from the main process (a collective call)."""
        index = self.accelerator.process_index
        records = self._gather_objects([episode_record(e, step, mode, index) for e in episodes])
        if self.accelerator.is_main_process:
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("a", encoding="utf-8") as f:
                for r in records:
                    f.write(json.dumps(r, default=str, ensure_ascii=False) + "\n")


def step_line(logs: dict[str, Any], max_steps: int | None = None) -> str | None:
    """One readable console line for a log of the trainer (None for logs that carry no episode numbers).

    E.g. `step 3/8 | reward 0.250 | success 0.25 | turns 4.1 | tokens 8.2K | rollout 30.1 s | update 5.2 s`: the
    reward is the task's own (tau2's), followed by `shaped 0.312` when the env shaped what the advantages saw.
    """
    prefix = "eval_" if "eval_episode/reward_mean" in logs else ""
    if prefix + "episode/reward_mean" not in logs:
        return None

    def get(name):
        return logs.get(prefix + name)

    step = logs.get("step")
    head = ("eval" if prefix else "step") + ("" if step is None else f" {step}" + (f"/{max_steps}" if max_steps else ""))
    tokens = (get("tokens/agent_mean") or 0.0) + (get("tokens/context_mean") or 0.0)
    def number(name, spec):  # a batch whose episodes all failed has no reward (NaN, or left out of the log)
        value = get(name)
        return "n/a" if value is None or value != value else format(value, spec)

    task = "episode/task_reward_mean" if get("episode/task_reward_mean") is not None else "episode/reward_mean"
    parts = [head, f"reward {number(task, '.3f')}"]
    if number(task, ".3f") != number("episode/reward_mean", ".3f"):  # a shaped reward: what the advantages saw
        parts.append(f"shaped {number('episode/reward_mean', '.3f')}")
    parts += [f"success {number('episode/success_rate', '.2f')}", f"turns {get('episode/turns_mean'):.1f}",
              f"tokens {tokens / 1000:.1f}K"]
    if get("user/prompt_tokens_mean"):  # an LLM user: what it read and wrote per episode
        user = (get("user/prompt_tokens_mean") or 0.0) + (get("user/completion_tokens_mean") or 0.0)
        parts.append(f"user {user / 1000:.1f}K")
    if get("episode/failed_ratio"):
        parts.append(f"failed {get('episode/failed_ratio'):.0%}")
    for name, label in (("time/rollout_s", "rollout"), ("time/update_s", "update")):
        if get(name) is not None:
            parts.append(f"{label} {get(name):.1f} s")
    if not prefix and logs.get("loss") is not None:
        parts.append(f"loss {logs['loss']:.4f}")
    return " | ".join(parts)
