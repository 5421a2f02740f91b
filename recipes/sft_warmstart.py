"""Warm-start a policy for GRPO: supervised fine-tuning on expert episodes of tau2 tasks, recorded through our env.

    python recipes/sft_warmstart.py                                     # tiny SinkMoe (configs/sft_tiny_cpu.yaml)
    python recipes/sft_warmstart.py --model_name_or_path PATH --use_peft true --output_dir outputs/sft-lora

The expert is `envs.OracleAgent` (tau2's gold actions) talking to the configured user simulator; its episodes are
recorded by the GRPO rollout worker (`trainer.expert`), so the SFT ids and loss mask are the ones GRPO would record
for the same messages, and the loss falls on the agent's tokens only. Every field of `WarmStartArguments`, TRL's
`SFTConfig` and `ModelConfig` can be set in the YAML given with `--config` and on the command line. Bad input
(unknown tasks, no expert-solvable task, a template that cannot carry the episodes, a checkpoint without a chat
template) fails with one `error:` line before training and writes nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

import recipe_utils as ru  # noqa: E402  (the recipes folder is on sys.path when a recipe runs)

DEFAULT_CONFIG = Path(__file__).parent / "configs" / "sft_tiny_cpu.yaml"


@dataclass
class WarmStartArguments:
    domain: str = field(default="retail", metadata={"help": "tau2 domain of the expert episodes."})
    split: str = field(default="train", metadata={
        "help": "Task split the tasks come from when `task_ids` is unset: tau2's, or synth-train (needs num_tasks)."})
    task_ids: list[str] | None = field(default=None, metadata={"help": "Tasks to record (default: the whole split)."})
    num_tasks: int | None = field(default=None, metadata={
        "help": "Only the first N tasks (of a synthesized split: synthesize N)."})
    task_seed: int = field(default=0, metadata={"help": "Seed of the synthesized splits (envs.synth)."})
    env_id: str = field(default="SinkFlex/Tau2Retail-v0", metadata={"help": "Gymnasium id of the environment."})
    env_kwargs: dict | str | None = field(default=None, metadata={"help": "gymnasium.make kwargs (user, ...); JSON ok."})
    episodes_per_task: int = field(default=1, metadata={"help": "Expert episodes recorded per task."})
    max_turns: int = field(default=40, metadata={"help": "Agent turns an expert episode may take."})
    max_episode_tokens: int = field(default=32768, metadata={"help": "Token budget of an expert episode."})
    base_size: str = field(default="tiny", metadata={
        "help": "Random-init SinkMoe size (`modeling_sinkmoe.tiny.SIZES`) built when model_name_or_path is null."})
    pack_episodes: bool = field(default=False, metadata={
        "help": "Train on packed, prefix-shared rows (trainer.PackedSFTTrainer: the GRPO update's forward, so the "
                "policy prompt every episode of a batch starts with is computed once); the same loss as unpacked."})
    max_packed_tokens: int | None = field(default=None, metadata={
        "help": "With pack_episodes: token budget of one packed row (None: the largest prefix tree)."})
    overwrite_output_dir: bool = field(default=False, metadata={"help": "Delete a previous run in output_dir first."})
    cpu_threads: int | None = ru.cpu_threads_field()


def parse_args(argv: list[str] | None = None):
    from trl import ModelConfig, SFTConfig

    script, args, model_args = ru.parse_recipe_args((WarmStartArguments, SFTConfig, ModelConfig), DEFAULT_CONFIG, argv)
    if isinstance(script.env_kwargs, str):
        script.env_kwargs = json.loads(script.env_kwargs)
    return script, args, model_args


def expert_dataset(script: WarmStartArguments, tasks, tokenizer, eos_ids: list[int]):
    """`(datasets.Dataset of input_ids/assistant_masks, per-task summary)`; RecipeError when nothing is usable."""
    from datasets import Dataset

    import envs
    from envs.catalog import row_task
    from trainer.budget import EXPERT_BUDGET
    from trainer.expert import ExpertError, record_expert_episodes, sft_row
    from trainer.rendering import ChatRenderer

    rows = [dict(row) for row in tasks for _ in range(script.episodes_per_task)]
    budget = replace(EXPERT_BUDGET, max_turns=script.max_turns, max_episode_tokens=script.max_episode_tokens,
                     max_new_tokens_per_turn=script.max_episode_tokens - 1)
    try:
        env_factory = budget.env_factory(script.env_id, ru.resolve_env_kwargs(script.env_kwargs))
    except ValueError as e:
        raise ru.RecipeError(str(e)) from e
    try:
        renderer = ChatRenderer(tokenizer, eos_ids)
    except ValueError as e:  # e.g. a template that is not prefix-preserving and has no training variant in TRL
        raise ru.RecipeError(f"cannot render episodes with this chat template: {e}") from e
    try:
        solved, unsolved = record_expert_episodes(
            env_factory, renderer, rows, lambda row: envs.OracleAgent(row_task(script.domain, row), script.domain),
            budget)
    except ExpertError as e:
        raise ru.RecipeError(f"cannot build the SFT dataset: {e}") from e
    for e in unsolved:
        print(f"note: task {e.row['task_id']!r} left out: the expert episode ended {e.reason!r} with reward {e.reward}")
    if not solved:
        raise ru.RecipeError(f"no expert-solvable task among {len(tasks)} of {script.domain}/{script.split}")
    data = [sft_row(e) for e in solved]
    summary = [{k: r[k] for k in ("task_id", "turns")} | {"tokens": len(r["input_ids"]),
                                                         "agent_tokens": sum(r["assistant_masks"])} for r in data]
    return Dataset.from_list([{"input_ids": r["input_ids"], "assistant_masks": r["assistant_masks"]} for r in data]), summary


def build(argv: list[str] | None = None):
    """Every check, the expert dataset and the `SFTTrainer`, before any training: `(trainer, summary)`."""
    from trl import SFTTrainer, get_peft_config

    from modeling_sinkmoe.tiny import SIZES
    from trainer import PackedSFTTrainer, adapter

    script, args, model_args = parse_args(argv)
    attn = ru.check_attn_implementation(model_args.attn_implementation)
    ru.check_output_dir(args.output_dir, args.resume_from_checkpoint, script.overwrite_output_dir)
    ru.use_cpu_threads(script.cpu_threads, args)
    if args.bf16 and not ru.cuda_in_use(args):
        args.bf16 = False  # CPU bf16 autocast is slower here and too coarse for the tiny model's loss
    tasks = ru.task_set(script.domain, script.split, script.task_ids, script.num_tasks, script.task_seed)
    # The dataset needs only the tokenizer: build it (and fail on its problems) before loading any weights.
    if script.base_size not in SIZES:
        raise ru.RecipeError(f"unknown base_size {script.base_size!r}; choose one of {', '.join(SIZES)}")
    model_path = str(model_args.model_name_or_path or ru.default_tiny_checkpoint(script.base_size))
    tokenizer, eos_ids = ru.load_tokenizer(model_path)
    if not getattr(tokenizer, "chat_template", None):
        raise ru.RecipeError(f"checkpoint {model_path!r} has no chat template; expert episodes need one to render")
    dataset, tasks = expert_dataset(script, tasks, tokenizer, eos_ids)
    model, tokenizer, _ = ru.load_model(model_path, attn, model_args.dtype)
    print(f"SFT dataset: {len(dataset)} expert episodes, {sum(t['tokens'] for t in tasks):,} tokens, "
          f"{sum(t['agent_tokens'] for t in tasks):,} of them trained on")
    packing = {"max_packed_tokens": script.max_packed_tokens} if script.pack_episodes else {}
    trainer = (PackedSFTTrainer if script.pack_episodes else SFTTrainer)(
        model, args=args, train_dataset=dataset, processing_class=tokenizer, peft_config=get_peft_config(model_args),
        **packing)
    if not script.pack_episodes:  # PackedSFTTrainer fits it itself; TRL's SFTTrainer does not
        adapter.fit_lm_head_tile(trainer.model, trainer.accelerator.device)
    return trainer, {"model": model_path, "attn_implementation": attn, "tasks": tasks, "output_dir": args.output_dir}


def main(argv: list[str] | None = None) -> dict:
    trainer, summary = build(argv)
    config = trainer.model.config.get_text_config()
    router_logits = getattr(config, "output_router_logits", None)
    start = time.perf_counter()
    trainer.train(resume_from_checkpoint=trainer.args.resume_from_checkpoint or None)
    if router_logits is not None:  # SFTTrainer turns it on for its aux loss; don't ship that into generation
        config.output_router_logits = False
    trainer.save_model(trainer.args.output_dir)
    losses = [row["loss"] for row in trainer.state.log_history if "loss" in row]
    summary |= {"steps": trainer.state.global_step, "train_seconds": round(time.perf_counter() - start, 1),
                "first_loss": losses[0] if losses else None, "last_loss": losses[-1] if losses else None}
    if trainer.is_world_process_zero():
        ru.write_atomic(Path(trainer.args.output_dir) / "sft_summary.json", json.dumps(summary, indent=2))
        print(f"SFT done: {summary['steps']} steps in {summary['train_seconds']} s, loss {summary['first_loss']} -> "
              f"{summary['last_loss']}; model in {trainer.args.output_dir}")
    return summary


def warm_start_checkpoint(config: Path = DEFAULT_CONFIG) -> Path:
    """The tiny SinkMoe after this script with `--config config`, in the cache folder, built the first time.

    The folder is named after the config's hash, so editing the config builds a new warm start; the build runs in a
    temporary folder that is renamed into place when complete, so an interrupted build leaves nothing usable behind.
    """
    text = Path(config).read_text(encoding="utf-8")
    path = ru.cache_dir() / f"warm-sinkmoe-{hashlib.sha256(text.encode()).hexdigest()[:12]}"
    if not (path / ru.COMPLETE_MARKER).exists():
        print(f"building the warm-start checkpoint (first use, a few minutes): {config.name} -> {path}", flush=True)
        ru.write_folder_atomic(path, lambda folder: main([
            "--config", str(config), "--output_dir", str(folder), "--overwrite_output_dir", "true",
            "--disable_tqdm", "true"]))
    return path


if __name__ == "__main__":
    ru.run_main(main)
