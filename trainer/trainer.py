"""`MultiTurnGRPOTrainer`: GRPO on multi-turn, dual-control episodes from Gymnasium envs, no reward function needed.

GRPOTrainer keeps everything after generation: reference/old logprobs, group-normalized advantages, the clipped
loss, vLLM weight sync, logging. This class replaces generation with the rollout worker through TRL's
`rollout_func` (the env's final reward reaches TRL as the one reward function, `env_reward`; the per-token
`env_mask` keeps env and template tokens out of the loss), and adds episode metrics, timing and the episode JSONL.
Its logprob passes (policy, old, reference) run padding-free on packed rows where the attention allows it
(`pack_updates`, `trainer/packing.py`). TRL internals are reached only through `trainer/adapter.py`. It does not
implement a new loss.
"""

from __future__ import annotations

import functools
import importlib
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from datasets import Dataset, IterableDataset
from transformers import PrinterCallback, ProgressCallback
from trl import GRPOTrainer

from modeling_sinkmoe.sink_flex import keep_attention
from trainer import adapter
from trainer.cached_generate import CachedGenerate
from trainer.config import MultiTurnGRPOConfig
from trainer.episode import AllEpisodesFailed, Episode
from trainer.metrics import EpisodeMetrics, step_line
from trainer.packing import UpdatePacker
from trainer.rendering import ChatRenderer
from trainer.rollout import RolloutWorker
from trainer.sampling import DynamicSampler

EPISODES_FILE = "episodes.jsonl"


def env_reward(prompts, completions, env_reward, **kwargs) -> list[float | None]:
    """The environment's episode reward, passed through from the rollout (TRL logs it as `rewards/env_reward`).
    None for an episode an infrastructure fault ended: TRL leaves it out of its group's baseline and gives it no
    advantage, instead of scoring it 0."""
    return [None if r is None else float(r) for r in env_reward]


def _check_dataset(name: str, dataset) -> None:
    if dataset is None:
        return
    if isinstance(dataset, dict):
        for key, value in dataset.items():
            _check_dataset(f"{name}[{key!r}]", value)
        return
    if not isinstance(dataset, (Dataset, IterableDataset)):
        raise TypeError(f"{name} must be a datasets.Dataset or IterableDataset, got {type(dataset).__name__}")
    if isinstance(dataset, Dataset) and len(dataset) == 0:
        raise ValueError(f"{name} is empty: it needs at least one row (each row is passed to env.reset as options)")


class _StepLines(ProgressCallback):
    """The progress bar, with one readable line per logged step instead of the whole metrics dict (the dict still
    goes to `report_to` and the log history)."""

    def on_log(self, args, state, control, logs=None, **kwargs):
        line = step_line({**(logs or {}), "step": state.global_step}, state.max_steps)
        if state.is_world_process_zero and line is not None:
            (self.training_bar.write if self.training_bar is not None else print)(line)


class _StepPrinter(PrinterCallback):
    """`disable_tqdm=True`: the same lines, printed."""

    def on_log(self, args, state, control, logs=None, **kwargs):
        line = step_line({**(logs or {}), "step": state.global_step}, state.max_steps)
        if state.is_world_process_zero and line is not None:
            print(line, flush=True)


def _keep_attention_in_checkpoints(args) -> None:
    """Add sink_flex's `keep_attention` context to the checkpoint kwargs transformers and TRL enable checkpointing
    with (after TRL's own adjustments, before `train()` enables it); torch takes a `context_fn` only without
    reentrancy, which TRL forces for PEFT under ZeRO-3."""
    kwargs = dict(args.activation_checkpointing_kwargs or {})
    if kwargs.get("use_reentrant", False):
        return
    kwargs.setdefault("use_reentrant", False)
    kwargs.setdefault("context_fn", keep_attention)
    args.activation_checkpointing_kwargs = args.gradient_checkpointing_kwargs = kwargs


class MultiTurnGRPOTrainer(adapter.GRPOHooks, GRPOTrainer):
    """GRPO over environment episodes. Each dataset row is one task; each group of G rollouts shares one task.

    Args:
        model: model id/path, `PreTrainedModel` or `PeftModel` (as for `GRPOTrainer`).
        args: a `MultiTurnGRPOConfig`.
        env_factory: zero-argument callable returning a Gymnasium env following the environment protocol
            (DESIGN.md); one env per concurrent rollout, pooled and reset between batches. If None,
            `gymnasium.make(args.env_id, **args.env_kwargs)`, with the budget's `max_turns` for SinkFlex's tau2
            envs (`trainer.budget.RolloutBudget.env_factory`).
        train_dataset / eval_dataset: rows passed to `env.reset(options=row)` (e.g. a `task_id` column).
        processing_class, callbacks, optimizers, peft_config: as for `GRPOTrainer`.

    Example::

        import envs, modeling_sinkmoe
        model, tokenizer = modeling_sinkmoe.loading.load_model_and_tokenizer(path, attn_implementation="sink_flex")
        args = MultiTurnGRPOConfig(output_dir="out", env_id="SinkFlex/Tau2Retail-v0", env_kwargs={"user": "scripted"},
                                   num_generations=8, per_device_train_batch_size=8, max_turns=30, beta=0.01)
        trainer = MultiTurnGRPOTrainer(model, args, train_dataset=envs.load_tasks("retail", "train"),
                                       processing_class=tokenizer)
        trainer.train()
    """

    def __init__(self, model, args: MultiTurnGRPOConfig | None = None, env_factory: Callable[[], Any] | None = None,
                 train_dataset=None, eval_dataset=None, processing_class=None, callbacks=None,
                 optimizers=(None, None), peft_config=None):
        args = args if args is not None else MultiTurnGRPOConfig(output_dir="multiturn-grpo")
        if not isinstance(args, MultiTurnGRPOConfig):
            raise TypeError(f"args must be a MultiTurnGRPOConfig, got {type(args).__name__}")
        if env_factory is None and args.env_id is None:
            raise ValueError("Pass env_factory, or set args.env_id to a registered Gymnasium id")
        if train_dataset is None:
            raise ValueError("train_dataset is required: its rows are the tasks passed to env.reset(options=row)")
        launched = int(os.environ.get("WORLD_SIZE", "1"))
        if launched > 1 and args.world_size == 1:  # else each process would train alone on its own copy
            raise ValueError(f"launched as {launched} processes but accelerate sees one: on CPU pass --use_cpu true")
        _check_dataset("train_dataset", train_dataset)
        _check_dataset("eval_dataset", eval_dataset)
        if env_factory is None and args.env_id.startswith("SinkFlex/"):
            importlib.import_module("envs")  # registers the SinkFlex/* Gymnasium ids
        self.env_factory = env_factory or args.rollout_budget.env_factory(args.env_id, args.env_kwargs)
        first_env = self.env_factory()  # fail fast on a broken factory; seeds the pool
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*'rollout_func'.*experimental", category=UserWarning)
            super().__init__(model, reward_funcs=[env_reward], args=args, train_dataset=train_dataset,
                             eval_dataset=eval_dataset, processing_class=processing_class, callbacks=callbacks,
                             optimizers=optimizers, peft_config=peft_config, rollout_func=self._rollout)
        if args.activation_checkpointing and args.checkpoint_keeps_attention:
            _keep_attention_in_checkpoints(args)
        if os.environ.get("ACCELERATE_USE_FSDP", "").lower() in ("1", "true") and not self.is_fsdp_enabled:
            # accelerate keeps its FSDP plugin only for GPU-type launches; on CPU the processes run plain DDP.
            warnings.warn("an FSDP launch runs as DDP here (accelerate: MULTI_CPU): parameters are replicated, "
                          "not sharded", stacklevel=2)
        for default, ours in ((ProgressCallback, _StepLines), (PrinterCallback, _StepPrinter)):
            if self.pop_callback(default) is not None:
                self.add_callback(ours)
        self.renderer = ChatRenderer(adapter.tokenizer(self), adapter.end_of_turn_ids(self), args.chat_template_kwargs,
                                     action_format=args.action_format)
        generate = functools.partial(adapter.generate, self)
        if args.rollout_kv_cache and adapter.hf_generation_is_local(self):
            generate = CachedGenerate(functools.partial(adapter.generation_model, self), adapter.generation_config(self),
                                      adapter.end_of_turn_ids(self), args.max_cached_tokens, batched=generate,
                                      min_prompt_tokens=args.kv_cache_min_prompt_tokens)
        self.rollout_worker = RolloutWorker(self.env_factory, self.renderer, generate, args.rollout_budget, args.seed,
                                            self.accelerator, first_env=first_env)
        self.update_packer = UpdatePacker(args.max_packed_tokens, args.share_prefixes) if args.pack_updates else None
        adapter.fit_lm_head_tile(self.model, self.accelerator.device)
        adapter.silence_unscored_warning()  # the rollout worker logs one line per failed episode instead
        self.dynamic_sampler = None
        if args.dynamic_sampling:
            if not isinstance(train_dataset, Dataset):
                raise ValueError("dynamic_sampling draws replacement tasks from the train dataset: it needs a "
                                 f"map-style datasets.Dataset, got {type(train_dataset).__name__}")
            rank = self.accelerator.process_index
            self.dynamic_sampler = DynamicSampler(
                train_dataset, args.num_generations, args.max_resample_rounds, seed=args.seed * 1_000_003 + rank,
                any_process=lambda flag: self.rollout_worker.global_max(int(flag)) > 0,
                extra_groups=args.oversample_groups)
        self.episode_metrics = EpisodeMetrics(self.accelerator, args.success_threshold, args.reward_window)
        self.evaluations: dict[int, list[float]] = {}  # eval step -> task reward of every scored episode
        self.episodes_path = Path(args.output_dir) / EPISODES_FILE
        self.last_episodes: list[Episode] = []
        self._rollout_seconds = 0.0

    def _rollout(self, prompts: list, trainer: GRPOTrainer) -> dict[str, Any]:
        """TRL's `rollout_func`: run the batch's episodes and hand TRL their tokens, masks and rewards."""
        start, rows = time.perf_counter(), adapter.current_rows(self)
        flat = set()
        if self.dynamic_sampler is not None and adapter.mode(self) == "train":
            rows, episodes, flat_left, stats = self.dynamic_sampler.sample(rows, self.rollout_worker.run,
                                                                           self.state.global_step)
            flat = set(flat_left)
            for name, value in stats.items():
                adapter.log_metric(self, name, value, "train")
        else:
            episodes = self.rollout_worker.run(rows)
        seconds = time.perf_counter() - start
        self._rollout_seconds += seconds
        self.last_episodes = episodes
        self._log_episodes(episodes, seconds)
        masked = self.args.mask_truncated_episodes
        no_loss = [e.failed or (masked and e.truncated) or i in flat for i, e in enumerate(episodes)]
        return adapter.rollout_output(
            prompt_ids=[e.prompt_ids for e in episodes],
            completion_ids=[e.completion_ids for e in episodes],
            env_mask=[[0] * len(e.env_mask) if drop else e.env_mask for e, drop in zip(episodes, no_loss, strict=True)],
            logprobs=[e.logprobs for e in episodes] if self.args.use_vllm else None,
            env_reward=[None if e.failed else e.reward for e in episodes],
        )

    def _log_episodes(self, episodes: list[Episode], rollout_seconds: float) -> None:
        """Log the batch's metrics and write its episodes. A training batch (over every process) whose episodes all
        ended by an infrastructure fault is written whatever `log_episodes_steps` says, then stops the run with its
        first error (checkpoints already saved stay as they are); an evaluation like it logs no reward (NaN)."""
        mode = adapter.mode(self)
        metrics = self.episode_metrics.compute(episodes, mode)
        for name, value in metrics.items():
            adapter.log_metric(self, name, value, mode)
        adapter.log_metric(self, "time/rollout_s", rollout_seconds, mode)
        if mode == "eval":
            self.evaluations.setdefault(self.state.global_step, []).extend(self.episode_metrics.last_task_rewards)
        step, every = self.state.global_step, self.args.log_episodes_steps
        all_failed = mode == "train" and metrics["episode/failed_ratio"] == 1.0  # gathered: every process agrees
        if all_failed or (every and step % every == 0):
            self.episode_metrics.write_jsonl(self.episodes_path, episodes, step, mode)
        if all_failed:
            first = next((f"{e.reason}: {e.error}" for e in episodes if e.failed), "on another process")
            raise AllEpisodesFailed(f"every episode of the training batch of step {step + 1} ended by an infrastructure "
                                    f"fault, so there is nothing to train on (first: {first}); episodes in "
                                    f"{self.episodes_path}")

    def training_step(self, model, inputs, num_items_in_batch=None):
        """Times the update: the step's wall time minus the rollout that `_prepare_inputs` ran inside it."""
        self._rollout_seconds, start = 0.0, time.perf_counter()
        loss = super().training_step(model, inputs, num_items_in_batch)
        adapter.log_metric(self, "time/update_s", time.perf_counter() - start - self._rollout_seconds, "train")
        return loss
