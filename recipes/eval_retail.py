"""Evaluate a checkpoint on tau2-bench retail the way the paper reports it: pass^1 (mean@1) and pass^k.

    python recipes/eval_retail.py --model_name_or_path outputs/grpo-retail-tiny --num_tasks 4 --num_trials 2

Episodes run through the trainer's own evaluation loop (`MultiTurnGRPOTrainer.evaluate`, no update), so pass^1 is
the same number the trainer logs as `eval_traces/val_reward_mean@1`. pass^k per task is tau2's unbiased estimator
(`tau2.metrics.agent_metrics.pass_hat_k`) over `num_trials` trials. Writes `results.json`, `tasks.csv` and
`episodes.jsonl` (every episode, whole) to `output_dir` and prints a per-task table.
"""

from __future__ import annotations

import csv
import io
import json
import os
import tempfile
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

import recipe_utils as ru  # noqa: E402


@dataclass
class EvalArguments:
    model_name_or_path: str | None = field(default=None, metadata={"help": "Checkpoint; default the tiny SinkMoe."})
    attn_implementation: str = field(default="sink_flex", metadata={"help": "eager, sdpa, flex_attention, sink_flex."})
    dtype: str = field(default="auto", metadata={
        "help": "Weights' dtype: auto (the checkpoint's), float32, bfloat16 or float16. bf16/fp16 weights run without "
                "autocast."})
    action_format: str = field(default="tools", metadata={
        "help": "tools (the chat template's tool calls; refused at start if TRL cannot parse them) or text."})
    domain: str = field(default="retail", metadata={"help": "tau2 domain."})
    split: str = field(default="test", metadata={
        "help": "Task split to evaluate on: tau2's (test, train, base) or synth-test / synth-train (need num_tasks)."})
    num_tasks: int | None = field(default=None, metadata={"help": "Evaluate the first N tasks of the split."})
    task_seed: int = field(default=0, metadata={"help": "Seed of the synthesized splits (envs.synth)."})
    task_ids: list[str] | None = field(default=None, metadata={"help": "Evaluate these tasks (overrides split)."})
    num_trials: int = field(default=1, metadata={"help": "Trials per task (k of pass^k)."})
    env_id: str = field(default="SinkFlex/Tau2Retail-v0", metadata={"help": "Gymnasium id of the environment."})
    env_kwargs: str = field(default='{"user": "scripted"}', metadata={"help": "JSON kwargs for gymnasium.make."})
    max_turns: int = field(default=30, metadata={"help": "Agent turns per episode."})
    max_new_tokens_per_turn: int = field(default=512, metadata={"help": "Tokens sampled per agent turn."})
    max_episode_tokens: int = field(default=32768, metadata={"help": "Cap on one episode's tokens."})
    temperature: float = field(default=1.0, metadata={"help": "Sampling temperature of the agent."})
    greedy: bool = field(default=False, metadata={
        "help": "Greedy decoding (the argmax token every step; temperature unused) instead of sampling."})
    tasks_per_batch: int = field(default=4, metadata={"help": "Tasks whose trials are generated together."})
    output_dir: str = field(default="outputs/eval-retail", metadata={"help": "Where results go."})
    seed: int = field(default=0, metadata={"help": "Sampling seed."})
    use_cpu: bool = field(default=False, metadata={"help": "Run on CPU even if a GPU exists."})
    cpu_threads: int | None = ru.cpu_threads_field()


def trainer_config(a: EvalArguments, workdir: str):
    from trainer import MultiTurnGRPOConfig

    group = a.num_trials
    return MultiTurnGRPOConfig(
        output_dir=workdir, env_id=a.env_id, env_kwargs=a.env_kwargs, max_turns=a.max_turns,
        max_new_tokens_per_turn=a.max_new_tokens_per_turn, max_episode_tokens=a.max_episode_tokens,
        temperature=a.temperature, seed=a.seed, use_cpu=a.use_cpu, report_to="none", log_episodes_steps=1,
        num_generations=max(2, group), num_generations_eval=group, per_device_train_batch_size=max(2, group),
        per_device_eval_batch_size=group * a.tasks_per_batch, disable_tqdm=False, action_format=a.action_format,
        bf16=False,  # no autocast: an evaluation runs in the dtype the weights were loaded in (--dtype)
        generation_kwargs={"do_sample": False} if a.greedy else None,
    )


def evaluate(a: EvalArguments) -> dict:

    from trainer import MultiTurnGRPOTrainer

    if a.num_trials < 1 or (a.num_tasks is not None and a.num_tasks < 1):
        raise ru.RecipeError("num_trials and num_tasks must be >= 1")
    if a.greedy and a.num_trials > 1:
        print("note: greedy trials of a task repeat one episode unless the user simulator samples")
    dtype = ru.check_dtype(a.dtype)
    attn = ru.check_attn_implementation(a.attn_implementation)
    tasks = ru.task_set(a.domain, a.split, a.task_ids, a.num_tasks, a.task_seed)
    with tempfile.TemporaryDirectory() as workdir:
        try:
            args = trainer_config(a, workdir)
        except ValueError as e:
            raise ru.RecipeError(str(e)) from e
        args.env_id = ru.env_id_for(a.domain, args.env_id)
        env_factory = args.rollout_budget.env_factory(args.env_id, ru.resolve_env_kwargs(args.env_kwargs))
        ru.probe_environment(env_factory, tasks[0])
        model, tokenizer, path = ru.load_model(a.model_name_or_path, attn, dtype, a.action_format)
        trainer = MultiTurnGRPOTrainer(model, args=args, env_factory=env_factory, train_dataset=tasks,
                                       eval_dataset=tasks, processing_class=tokenizer)
        logged = trainer.evaluate()
        episodes = [json.loads(line) for line in (Path(workdir) / "episodes.jsonl").read_text().splitlines()]
    try:
        res = results(a, path, attn, episodes, logged)
    except ru.RecipeError as e:  # keep what ran: the episodes say what failed
        ru.write_jsonl_atomic(Path(a.output_dir) / "episodes.jsonl", episodes)
        raise ru.RecipeError(f"{e} (episodes in {Path(a.output_dir) / 'episodes.jsonl'})") from e
    res["dtype"] = str(model.dtype).removeprefix("torch.")  # what the weights ran in (`auto`: the checkpoint's)
    res["episodes"] = episodes
    return res


def results(a: EvalArguments, path: str, attn: str, episodes: list[dict], logged: dict) -> dict:
    """pass^k per task and overall. Episodes ended by an infrastructure fault (the env failed or timed out, a reply
    could not be rendered: `trainer.episode.FAILURES`) measure nothing about the agent: they are counted beside the
    scores, never averaged in as zeros; when no episode ran to an end there is no score, and that is an error."""
    from trainer.episode import FAILURES
    from trainer.metrics import standard_error

    per_task: dict[str, list[float]] = defaultdict(list)
    faults: dict[str, list[str]] = defaultdict(list)  # task -> termination reasons of its faulted episodes
    first_fault = None
    evaluated = [e for e in episodes if e["mode"] == "eval"]
    for e in evaluated:
        task_id = str(e["row"]["task_id"])
        if e.get("termination_reason") in FAILURES:
            faults[task_id].append(e["termination_reason"])
            first_fault = first_fault or f"{e['termination_reason']}: {e.get('error')}"
        else:
            per_task[task_id].append(float(e.get("task_reward", e["reward"])))  # tau2's grade, never a shaped one
    if not per_task:
        raise ru.RecipeError(f"no episode ran to an end: {sum(map(len, faults.values()))} ended by an infrastructure "
                             f"fault (first: {first_fault or 'no evaluation episode'}); there is no score to report")
    k = a.num_trials
    rows = [_task_row(t, per_task.get(t, []), len(faults.get(t, [])), k) for t in {**per_task, **faults}]

    def mean(key):
        values = [r[key] for r in rows if r[key] is not None]
        return sum(values) / len(values) if values else None

    return {
        "model": path, "attn_implementation": attn, "action_format": a.action_format,
        "domain": a.domain, "split": None if a.task_ids else a.split,
        "task_ids": list(per_task) if a.task_ids else None, "tasks": len(per_task), "trials": k,
        "decoding": "greedy" if a.greedy else f"sampled at temperature {a.temperature}",
        "reward_mean@1": mean("reward_mean"), "reward_se@1": standard_error([r for v in per_task.values() for r in v]),
        **{f"pass^{j}": mean(f"pass^{j}") for j in range(1, k + 1)},
        "faulted_episodes": sum(map(len, faults.values())),
        "faults": dict(Counter(reason for reasons in faults.values() for reason in reasons)),
        "user_usage": _user_usage(evaluated),
        "trainer_logged_val_reward_mean@1": logged.get("eval_traces/val_reward_mean@1"),
        "per_task": rows,
    }


def _user_usage(episodes: list[dict]) -> dict:
    """The user simulator's calls and tokens over the run, and per episode (what pricing a run needs)."""
    from trainer.metrics import USER_USAGE

    totals = Counter()
    for e in episodes:
        totals.update(e.get("user_usage") or {})
    n = max(len(episodes), 1)
    return {**{k: totals[k] for k in USER_USAGE}, **{f"{k}_per_episode": round(totals[k] / n, 1) for k in USER_USAGE}}


def _task_row(task_id: str, rewards: list[float], faulted: int, k: int) -> dict:
    """One task's trials that ran to an end; pass^j needs at least j of them (None otherwise)."""
    from tau2.metrics.agent_metrics import is_successful, pass_hat_k

    n, successes = len(rewards), sum(is_successful(r) for r in rewards)
    return {"task_id": task_id, "trials": n, "faulted": faulted, "successes": successes,
            "reward_mean": sum(rewards) / n if n else None,
            **{f"pass^{j}": pass_hat_k(n, successes, j) if j <= n else None for j in range(1, k + 1)}}


def write_outputs(res: dict, output_dir: str) -> None:
    out = Path(output_dir)
    ru.write_jsonl_atomic(out / "episodes.jsonl", res.get("episodes", []))
    ru.write_atomic(out / "results.json", json.dumps({k: v for k, v in res.items() if k != "episodes"}, indent=2))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(res["per_task"][0]))
    writer.writeheader()
    writer.writerows(res["per_task"])
    ru.write_atomic(out / "tasks.csv", buf.getvalue())


def print_table(res: dict) -> None:
    k = res["trials"]
    head = ["task_id", "trials", "faulted", "successes", "reward_mean", *[f"pass^{j}" for j in range(1, k + 1)]]

    def cell(value):
        return "-" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value)

    print("\n| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for row in res["per_task"]:
        print("| " + " | ".join(cell(row[h]) for h in head) + " |")
    scores = ", ".join(f"pass^{j} = {cell(res[f'pass^{j}'])}" for j in range(1, k + 1))
    ids = res["task_ids"] or []
    named = " ".join(ids[:8]) + (f" ... ({len(ids)} tasks)" if len(ids) > 8 else "")
    where = f"{res['domain']}/{res['split']}" if res["split"] else f"{res['domain']} tasks {named}"
    print(f"\n{where}, {res['tasks']} tasks x {k} trials, {res['decoding']}: {scores}")
    usage = res["user_usage"]
    if usage["calls"]:
        print(f"user simulator: {usage['calls']} calls, {usage['prompt_tokens']} prompt and "
              f"{usage['completion_tokens']} completion tokens ({usage['prompt_tokens_per_episode']:.0f} and "
              f"{usage['completion_tokens_per_episode']:.0f} per episode)")
    if res["faulted_episodes"]:
        reasons = ", ".join(f"{r}: {n}" for r, n in res["faults"].items())
        print(f"{res['faulted_episodes']} episodes ended by an infrastructure fault ({reasons}) are counted here and "
              "left out of the scores above")


def main(argv: list[str] | None = None) -> dict:
    from transformers import HfArgumentParser

    (a,) = HfArgumentParser(EvalArguments).parse_args_into_dataclasses(argv)
    ru.use_cpu_threads(a.cpu_threads, a)
    res = evaluate(a)
    write_outputs(res, a.output_dir)
    print_table(res)
    return res


if __name__ == "__main__":
    ru.run_main(main)
