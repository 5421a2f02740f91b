"""Task sets as ``datasets.Dataset`` rows that ``Tau2Env.reset`` takes as options: tau2's splits and synthesized ones.

A row of a tau2 split names its task (``task_id``); a row of a synthesized split (``synth-train``, ``synth-test``)
also carries the task itself as tau2 JSON (``task``), so any process, thread or rank resets on it without
synthesizing again. Building and verifying synthesized tasks is ``envs.synth``'s; this module only lists them.
"""

from __future__ import annotations

from tau2.data_model.tasks import Task

from envs import synth
from envs.tasks import domain_data, get_task, split_ids


def load_tasks(domain: str = "retail", split: str = "train", n: int | None = None, seed: int = 0):
    """The tasks of ``split`` as a ``datasets.Dataset``; each row is a valid ``reset`` ``options``.

    tau2 splits (``train``, ``test``, ``base``, ...): the first ``n`` tasks (all by default; ``seed`` unused).
    Synthesized splits (retail only): the first ``n`` verified tasks under ``seed`` (``n`` required).
    Columns: ``task_id``, ``domain`` (checked by ``reset``), ``split`` (informational), and for synthesized
    rows ``task``.
    """
    from datasets import Dataset  # imported here: a second of import time that env users may not need

    if n is not None and n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if split in synth.SPLITS:
        if domain != synth.DOMAIN:
            raise ValueError(f"Synthesized splits exist for tau2 domain {synth.DOMAIN!r} only, not {domain!r}.")
        if n is None:
            raise ValueError(f"Synthesized split {split!r} needs n, the number of tasks to synthesize.")
        rows = [_row(domain, t.id, split, t) for t in synth.synthesize(split, n, seed).tasks]
    else:
        ids = split_ids(domain, split)[:n]
        rows = [_row(domain, t, split, None) for t in ids]
    return Dataset.from_list(_uniform(rows))


def task_rows(domain: str, task_ids: list[str], split: str = "named") -> list[dict]:
    """Rows for named tasks: tau2 ids of ``domain`` or synthesized ids; ValueError names every unknown id."""
    known = domain_data(domain).tasks
    rows, unknown = [], []
    for task_id in map(str, task_ids):
        if synth.parse_task_id(task_id) is not None and domain == synth.DOMAIN:
            try:
                rows.append(_row(domain, task_id, split, synth.synthesized_task(task_id)))
            except ValueError:
                unknown.append(task_id)
        elif task_id in known:
            rows.append(_row(domain, task_id, split, None))
        else:
            unknown.append(task_id)
    if unknown:
        raise ValueError(f"unknown {domain} task ids: {', '.join(unknown)}")
    return _uniform(rows)


def row_task(domain: str, row: dict) -> Task:
    """The tau2 ``Task`` a row stands for (what ``Tau2Env.reset`` plays for it)."""
    task = row.get("task")
    if task is None:
        return get_task(domain, str(row["task_id"]))
    return task if isinstance(task, Task) else Task.model_validate_json(task)


def _row(domain: str, task_id: str, split: str, task: Task | None) -> dict:
    return {"task_id": task_id, "domain": domain, "split": split,
            "task": None if task is None else task.model_dump_json()}


def _uniform(rows: list[dict]) -> list[dict]:
    """tau2-only rows keep the three columns they always had; a ``task`` column appears with synthesized rows."""
    if all(r["task"] is None for r in rows):
        return [{k: v for k, v in r.items() if k != "task"} for r in rows]
    return rows
