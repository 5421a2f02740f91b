"""Train a tool-using agent on tau2-bench retail (or another tau2 domain) with multi-turn GRPO.

    accelerate launch recipes/grpo_retail.py                                   # tiny CPU default (configs/tiny_cpu.yaml)
    accelerate launch recipes/grpo_retail.py --config recipes/configs/telecom_tiny_cpu.yaml    # telecom: the user acts
    accelerate launch --config_file recipes/accelerate/fsdp2.yaml recipes/grpo_retail.py \
        --config recipes/configs/gpt_oss_20b.yaml
    python recipes/grpo_retail.py --config recipes/configs/gpt_oss_20b.yaml --dry_run true \
        --accelerate_config recipes/accelerate/fsdp2.yaml                     # any machine: what the run needs

Every field of the three dataclasses (`RetailArguments`, `MultiTurnGRPOConfig`, TRL's `ModelConfig`) can be set in the
YAML given with `--config` and overridden on the command line. Without `--config`, `configs/tiny_cpu.yaml` applies.
`output_dir` ends up with the final model, `metrics.jsonl`, `episodes.jsonl`, `learning_curve.png` and
`summary.json`. Bad input fails with one `error:` line before training starts. `--dry_run true` prints what the run
needs (servers and their start commands, the user endpoint, GPUs) and the problems found, without loading weights
or training (`dry_run.py`).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

import dry_run  # noqa: E402  (the recipes folder is on sys.path when a recipe runs)
import recipe_utils as ru  # noqa: E402
import sft_warmstart  # noqa: E402  (builds the warm start)

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "tiny_cpu.yaml"


@dataclass
class RetailArguments:
    domain: str = field(default="retail", metadata={"help": "tau2 domain whose tasks are trained on."})
    train_split: str = field(default="train", metadata={
        "help": "Task split trained on: tau2's (train, test, base) or synthesized (synth-train; needs num_train_tasks)."})
    eval_split: str = field(default="test", metadata={
        "help": "Held-out split for the validation reward mean@1 (synth-test needs num_eval_tasks)."})
    task_ids: list[str] | None = field(
        default=None, metadata={"help": "Train on these task ids only (any split of the domain); default: train_split."})
    num_train_tasks: int | None = field(default=None, metadata={
        "help": "Use only the first N training tasks (of a synthesized split: synthesize N)."})
    num_eval_tasks: int | None = field(default=None, metadata={"help": "Validate on the first N held-out tasks."})
    task_seed: int = field(default=0, metadata={"help": "Seed of the synthesized splits (envs.synth)."})
    eval_task_ids: list[str] | None = field(
        default=None, metadata={"help": "Evaluate on these task ids instead of eval_split (e.g. the training tasks)."})
    warm_start_config: str = field(default="sft_tiny_cpu.yaml", metadata={
        "help": "SFT config (a path, or a name in recipes/configs) whose result, built once into the cache folder, is "
                "the start model when model_name_or_path is null."})
    overwrite_output_dir: bool = field(default=False, metadata={"help": "Delete a previous run in output_dir first."})
    dry_run: bool = field(default=False, metadata={
        "help": "Print the plan (policy model and its vLLM server command, user endpoint and model name, tasks, world "
                "size, devices) and its problems, then exit without loading weights or training: 0 if none, else "
                "one error: line (recipes/dry_run.py). Needs no GPU; contacts nothing."})
    cpu_threads: int | None = ru.cpu_threads_field()
    accelerate_config: str | None = field(default=None, metadata={
        "help": "Dry run only: the accelerate config the run will be launched with (accelerate launch --config_file), "
                "for its world size and backend; default: WORLD_SIZE or 1. A real run uses its launcher's."})


def parse_args(argv: list[str] | None = None):
    from trl import ModelConfig

    from trainer import MultiTurnGRPOConfig

    script, args, model_args = ru.parse_recipe_args((RetailArguments, MultiTurnGRPOConfig, ModelConfig),
                                                    DEFAULT_CONFIG, argv)
    return script, args, model_args


def task_datasets(script: RetailArguments):
    train = ru.task_set(script.domain, script.train_split, script.task_ids, script.num_train_tasks, script.task_seed)
    evaluation = ru.task_set(script.domain, script.eval_split, script.eval_task_ids, script.num_eval_tasks,
                             script.task_seed)
    return train, (evaluation if len(evaluation) else None)


def warm_start(script: RetailArguments):
    config = Path(script.warm_start_config)
    if not config.exists():
        config = Path(__file__).parent / "configs" / config
    if not config.exists():
        raise ru.RecipeError(f"warm_start_config {script.warm_start_config!r} is neither a file nor a config in "
                             f"{Path(__file__).parent / 'configs'}")
    return sft_warmstart.warm_start_checkpoint(config)


def resume_point(args) -> str | None:
    """`--resume_from_checkpoint true` means the newest complete checkpoint in output_dir; a path is taken as is."""
    value = args.resume_from_checkpoint
    if value in (None, False, "", "false", "False"):
        return None
    removed = ru.remove_incomplete_checkpoints(args.output_dir)
    if removed:
        print(f"removed incomplete checkpoints: {', '.join(p.name for p in removed)}")
    if value in (True, "true", "True"):
        complete = ru.complete_checkpoints(args.output_dir)
        if not complete:
            raise ru.RecipeError(f"no complete checkpoint to resume from in {args.output_dir!r}")
        return str(complete[-1])
    if not (Path(value) / ru.COMPLETE_MARKER).exists():
        raise ru.RecipeError(f"{value!r} is not a complete checkpoint of this recipe")
    return value


def make_callback(output_dir: str):
    from transformers import TrainerCallback

    class RecipeCallback(TrainerCallback):
        """Marks finished checkpoints, keeps metrics.jsonl current, and turns Ctrl-C into a clean stop."""

        interrupted = False

        def on_save(self, args, state, control, **kwargs):
            if state.is_world_process_zero:
                (Path(output_dir) / f"checkpoint-{state.global_step}" / ru.COMPLETE_MARKER).touch()

        def on_log(self, args, state, control, logs=None, **kwargs):
            if state.is_world_process_zero:
                ru.write_jsonl_atomic(Path(output_dir) / "metrics.jsonl", state.log_history)

        def on_step_end(self, args, state, control, **kwargs):
            if self.interrupted:
                control.should_save = control.should_training_stop = True

    return RecipeCallback()


def handle_ctrl_c(callback):
    """First Ctrl-C: finish the step, save a complete checkpoint, stop. Second: stop now (the partial save, if any,
    has no completion marker and is removed on resume)."""

    def on_sigint(signum, frame):
        if callback.interrupted:
            raise KeyboardInterrupt
        callback.interrupted = True
        print("\ninterrupted: finishing this step and saving a checkpoint (Ctrl-C again to stop now)", file=sys.stderr)

    return signal.signal(signal.SIGINT, on_sigint)


def main(argv: list[str] | None = None, callbacks: tuple = ()) -> dict:
    from trl import get_peft_config

    import envs  # noqa: F401  (registers the Gymnasium ids)
    from trainer import MultiTurnGRPOTrainer

    script, args, model_args, parse_note = dry_run.parse(parse_args, argv)
    if script.dry_run:
        return dry_run.report(script, args, model_args, parse_note)
    attn = ru.check_attn_implementation(model_args.attn_implementation)
    ru.check_output_dir(args.output_dir, args.resume_from_checkpoint, script.overwrite_output_dir)
    ru.use_cpu_threads(script.cpu_threads, args)  # before the warm-start build, which runs in this process
    resume = resume_point(args)
    train, evaluation = task_datasets(script)
    args.env_id = ru.env_id_for(script.domain, args.env_id)
    env_factory = args.rollout_budget.env_factory(args.env_id, ru.resolve_env_kwargs(args.env_kwargs))
    ru.probe_environment(env_factory, train[0])
    model_path = model_args.model_name_or_path or warm_start(script)
    model, tokenizer, model_path = ru.load_model(model_path, attn, model_args.dtype, args.action_format)

    callback = make_callback(args.output_dir)
    trainer = MultiTurnGRPOTrainer(model, args=args, env_factory=env_factory, train_dataset=train,
                                   eval_dataset=evaluation, processing_class=tokenizer,
                                   callbacks=[callback, *callbacks], peft_config=get_peft_config(model_args))
    previous = handle_ctrl_c(callback)
    start = time.perf_counter()
    try:
        trainer.train(resume_from_checkpoint=resume)
    finally:
        signal.signal(signal.SIGINT, previous)
    seconds = time.perf_counter() - start
    if not callback.interrupted:
        trainer.save_model(args.output_dir)
    summary = summarize(trainer, model_path, attn, seconds, interrupted=callback.interrupted)
    if trainer.is_world_process_zero():
        out = Path(args.output_dir)
        ru.write_jsonl_atomic(out / "metrics.jsonl", trainer.state.log_history)
        ru.plot_learning_curve(trainer.state.log_history, out / "learning_curve.png")
        ru.write_atomic(out / "summary.json", json.dumps(summary, indent=2))
        print_summary(summary)
    return summary


def summarize(trainer, model_path: str, attn: str, seconds: float, interrupted: bool) -> dict:
    history = trainer.state.log_history

    def series(key):  # a batch with no scored episode logs no reward (None or NaN): not a point of the curve
        return [(row["step"], row[key]) for row in history if row.get(key) is not None and row[key] == row[key]]

    return {
        "model": model_path,
        "attn_implementation": attn,
        "steps": trainer.state.global_step,
        "train_seconds": round(seconds, 1),
        "interrupted": interrupted,
        "train_reward": series("episode/task_reward_mean"),
        "trajectory_reward_proxy": series("traces/trajectory_reward_proxy"),
        "val_reward_mean@1": series("eval_traces/val_reward_mean@1"),
        "evaluations": [{"step": step, **mean_and_se(rewards)} for step, rewards in sorted(trainer.evaluations.items())],
        "eval_success_rate": series("eval_episode/success_rate"),
        "failed_ratio": series("episode/failed_ratio"),
        "user_prompt_tokens_per_episode": series("user/prompt_tokens_mean"),
        "user_completion_tokens_per_episode": series("user/completion_tokens_mean"),
        "output_dir": trainer.args.output_dir,
    }


def mean_and_se(rewards: list[float]) -> dict:
    from trainer.metrics import standard_error

    n = len(rewards)
    return {"episodes": n, "mean": sum(rewards) / n if n else None, "se": standard_error(rewards) if n > 1 else None}


def evaluation_change(evaluations: list[dict]) -> str:
    """First -> last evaluation of the task reward, each with its standard error, and how many standard errors
    of the difference the change is (the two evaluations are independent samples)."""
    if not evaluations or evaluations[0]["mean"] is None:
        return "n/a"

    def one(e):
        se = "" if e["se"] is None else f" ± {e['se']:.3f}"
        return f"{e['mean']:.3f}{se} (step {e['step']}, {e['episodes']} episodes)"

    first, last = evaluations[0], evaluations[-1]
    if len(evaluations) < 2 or last["mean"] is None:
        return one(first)
    change = last["mean"] - first["mean"]
    se = (first["se"] ** 2 + last["se"] ** 2) ** 0.5 if first["se"] is not None and last["se"] is not None else None
    ratio = f" = {change / se:+.1f} SE" if se else ""
    return f"{one(first)} -> {one(last)}, {change:+.3f}{ratio}"


def user_tokens(summary: dict) -> str:
    prompt, completion = summary["user_prompt_tokens_per_episode"], summary["user_completion_tokens_per_episode"]
    if not prompt or not prompt[-1][1]:
        return "none (no LLM user)"
    return f"{prompt[-1][1]:.0f} prompt + {completion[-1][1]:.0f} completion (step {prompt[-1][0]})"


def print_summary(summary: dict) -> None:
    def last(key):
        values = summary[key]
        return f"{values[-1][1]:.3f} (step {values[-1][0]})" if values else "n/a"

    def before_after(key):
        values = summary[key]
        if len(values) < 2:
            return last(key)
        (s0, v0), (s1, v1) = values[0], values[-1]
        return f"{v0:.3f} (step {s0}) -> {v1:.3f} (step {s1}), {v1 - v0:+.3f}"

    rows = [
        ("model", summary["model"]),
        ("attn_implementation", summary["attn_implementation"]),
        ("steps", summary["steps"]),
        ("train time", f"{summary['train_seconds']} s"),
        ("eval reward (tau2) ± SE, first -> last", evaluation_change(summary["evaluations"])),
        ("eval success rate, first -> last", before_after("eval_success_rate")),
        ("train reward, first -> last batch", before_after("train_reward")),
        ("trajectory reward proxy", last("trajectory_reward_proxy")),
        ("failed episodes (infrastructure), last batch", last("failed_ratio")),
        ("user simulator tokens per episode, last batch", user_tokens(summary)),
        ("output_dir", summary["output_dir"]),
    ]
    width = max(len(k) for k, _ in rows)
    print("\n| " + "what".ljust(width) + " | value |\n|" + "-" * (width + 2) + "|-------|")
    for key, value in rows:
        print(f"| {key.ljust(width)} | {value} |")


if __name__ == "__main__":
    ru.run_main(main)
