"""Dynamic sampling (DAPO): training groups whose rewards are all equal carry no advantage, so they are replaced by
groups of other tasks, drawn where outcomes have been mixed: first by extra groups rolled out in the same pass as the
batch (DAPO over-samples the same way), then by rolling out again, until the batch has signal or the budget is spent.

TRL's `GRPOWithReplayBufferTrainer` answers the same problem by refilling flat groups with earlier high-reward groups;
that replays stale, off-policy episodes whose old logprobs TRL would have to trust, and it lives in `trl.experimental`.
Rolling out again keeps every group on-policy. This module decides which groups to redo and on which task; the
rollout worker runs them. It does not touch TRL.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from trainer.episode import Episode


def task_key(row: dict[str, Any]) -> str:
    """What identifies a row's task: its `task_id`, else the whole row."""
    task_id = row.get("task_id")
    return str(task_id) if task_id is not None else json.dumps(row, sort_keys=True, default=str)


def is_flat(group: Sequence[Episode]) -> bool:
    """No advantage to learn from: fewer than two scored episodes, or all their rewards equal."""
    rewards = [e.reward for e in group if not e.failed]
    return len(rewards) < 2 or max(rewards) - min(rewards) < 1e-9


class DynamicSampler:
    """Refills flat groups of a training batch. Groups are the consecutive `group_size` rows TRL's sampler yields
    (one task each), so they must not span processes: the process's batch is a whole number of groups.

    Replacement tasks come from `rows` (the train dataset), drawn with weight (mixed + 1) / (groups + 2): the share
    of that task's groups in this run that had signal, with a uniform prior, so a task the policy always or never
    solves is drawn less and less (a curriculum that follows the policy instead of the warm start).

    `extra_groups` groups are drawn that way before the batch's rollout and rolled out with it (:meth:`sample`):
    a batched decode costs little per extra row, while a refill round costs a whole rollout pass, most of its time
    in per-step work that does not shrink with fewer rows. Extras with signal replace the batch's flat groups in
    draw order; the others are dropped, their outcomes still counted in the weights.

    `any_process(flag)` is True when `flag` is True on any process: every process runs the same number of refill
    rounds (possibly with no episode of its own), since generation and forwards may be collective.
    """

    def __init__(self, rows: Sequence[dict[str, Any]], group_size: int, max_rounds: int, seed: int,
                 any_process: Callable[[bool], bool] = bool, extra_groups: int = 0):
        if group_size < 2:
            raise ValueError(f"dynamic sampling needs groups of at least 2 rollouts, got num_generations={group_size}")
        if extra_groups < 0:
            raise ValueError(f"dynamic sampling: extra_groups must be >= 0, got {extra_groups}")
        self.rows, self.group_size, self.max_rounds, self.seed = [dict(r) for r in rows], group_size, max_rounds, seed
        self.extra_groups = extra_groups
        self.keys = [task_key(r) for r in self.rows]
        self.any_process = any_process
        self.groups: dict[str, int] = defaultdict(int)
        self.mixed: dict[str, int] = defaultdict(int)

    def weights(self) -> np.ndarray:
        w = np.array([(self.mixed[k] + 1) / (self.groups[k] + 2) for k in self.keys], dtype=np.float64)
        return w / w.sum()

    def split(self, rows: Sequence[dict], episodes: list[Episode]) -> list[range]:
        if len(episodes) % self.group_size:
            raise ValueError(f"dynamic sampling: this process's batch has {len(episodes)} rollouts, not a whole number "
                             f"of groups of num_generations={self.group_size}; make per_device_train_batch_size x "
                             "steps_per_generation a multiple of num_generations")
        spans = [range(i, i + self.group_size) for i in range(0, len(episodes), self.group_size)]
        for span in spans:
            if len({task_key(rows[i]) for i in span}) != 1:
                raise ValueError(f"dynamic sampling: rows {span.start}-{span.stop - 1} are not one task's group")
        return spans

    def observe(self, rows: Sequence[dict], episodes: list[Episode], spans: list[range]) -> list[range]:
        """Count each group's outcome for the task weights; return the flat ones."""
        flat = []
        for span in spans:
            key, group_flat = task_key(rows[span.start]), is_flat([episodes[i] for i in span])
            self.groups[key] += 1
            self.mixed[key] += int(not group_flat)
            if group_flat:
                flat.append(span)
        return flat

    def draw(self, n: int, seed: Sequence[int]) -> list[dict]:
        """`n` groups' rows (each task repeated `group_size` times), tasks drawn by :meth:`weights`."""
        rng = np.random.default_rng(list(seed))
        drawn = [self.rows[int(i)] for i in rng.choice(len(self.rows), size=n, p=self.weights())]
        return [dict(row) for row in drawn for _ in range(self.group_size)]

    def sample(self, rows: list[dict], run: Callable[[list[dict]], list[Episode]], step: int
               ) -> tuple[list[dict], list[Episode], list[int], dict[str, float]]:
        """Roll out a training batch with `extra_groups` drawn groups beside it, put extras with signal in place of
        its flat groups (the first flat group gets the first such extra), then roll out again what is still flat,
        as :meth:`refill` does. Returns what :meth:`refill` returns."""
        rows = list(rows)
        extra = self.draw(self.extra_groups, (self.seed, step, 0, 1)) if self.extra_groups else []
        everything = run(rows + extra)
        episodes, extra_episodes = everything[: len(rows)], everything[len(rows):]
        spans = self.split(rows, episodes)
        flat = self.observe(rows, episodes, spans)
        extra_spans = self.split(extra, extra_episodes) if extra else []
        extra_flat = self.observe(extra, extra_episodes, extra_spans)
        usable = [span for span in extra_spans if span not in extra_flat][: len(flat)]
        for span, replacement in zip(flat, usable, strict=False):
            for i, j in zip(span, replacement, strict=True):
                rows[i], episodes[i] = extra[j], extra_episodes[j]
        rows, episodes, flat_left, stats = self._rounds(rows, episodes, spans, flat[len(usable):], run, step,
                                                        len(flat))
        stats["sampling/extra_groups_used"] = float(len(usable))
        return rows, episodes, flat_left, stats

    def refill(self, rows: list[dict], episodes: list[Episode], run: Callable[[list[dict]], list[Episode]],
               step: int) -> tuple[list[dict], list[Episode], list[int], dict[str, float]]:
        """Roll out flat groups again on drawn tasks, up to `max_rounds` times. Returns the batch's rows and
        episodes (flat groups replaced in place), the rows of the groups still flat (for the caller to give no
        loss, as DAPO drops them) and the counts to log."""
        rows, episodes = list(rows), list(episodes)
        spans = self.split(rows, episodes)
        flat = self.observe(rows, episodes, spans)
        return self._rounds(rows, episodes, spans, flat, run, step, len(flat))

    def _rounds(self, rows, episodes, spans, flat, run, step: int, first: int):
        redone = 0
        for round_ in range(self.max_rounds):
            if not self.any_process(bool(flat)):
                break
            batch = self.draw(len(flat), (self.seed, step, round_))
            fresh = run(batch)
            redone += len(fresh)
            for j, span in enumerate(flat):
                for k, i in enumerate(span):
                    rows[i], episodes[i] = batch[j * self.group_size + k], fresh[j * self.group_size + k]
            flat = self.observe(rows, episodes, flat)
        n = max(len(spans), 1)
        stats = {"sampling/flat_groups_first": first / n, "sampling/flat_groups_left": len(flat) / n,
                 "sampling/resampled_episodes": float(redone)}
        return rows, episodes, [i for span in flat for i in span], stats
