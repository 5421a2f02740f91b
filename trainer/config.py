"""`MultiTurnGRPOConfig`: GRPOConfig plus the multi-turn rollout budgets, the environment, and the episode logging.

The defaults of the inherited loss fields are set to the paper's objective (DESIGN.md, "Trainer"): DAPO token-sum
normalization, token-level clipped ratio, plain k3 KL without the importance-sampling correction, group-normalized
advantages, no MoE load-balancing term. It leaves generation settings (temperature, vLLM, ...) to GRPOConfig, and
refuses the GRPOConfig fields whose TRL meaning the multi-turn rollout replaces (`REFUSED_GRPO_FIELDS`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields

import torch
from trl import GRPOConfig

from trainer.budget import RolloutBudget

ACTION_FORMATS = ("tools", "text")

# Every field GRPOConfig adds to TrainingArguments is in exactly one of the two tables below, so that a TRL setting
# either means here what it means in TRL or is an error (tests/test_trainer_config.py walks the fields, so a TRL
# upgrade that adds one fails there until it is classified).
#
# Refused: the multi-turn rollout replaces what they control, so a value other than TRL's default is a ValueError
# naming what to use instead.
REFUSED_GRPO_FIELDS: dict[str, str] = {
    # TRL's cap on a whole completion; here the cap of one generate call (one turn), set from max_new_tokens_per_turn.
    "max_completion_length": "use max_new_tokens_per_turn (per turn) and max_episode_tokens (per episode)",
    # TRL masks a completion whose last token is not an end of turn, which misses the episodes a budget ended
    # between turns (max_turns, max_episode_tokens): their last sampled turn was closed.
    "mask_truncated_completions": "use mask_truncated_episodes (every episode a budget ended gets no loss tokens)",
    # Caps TRL's own tool loop, which never runs: the rollout passes no `tools`, the env executes the calls.
    "max_tool_calling_iterations": "use max_turns (agent turns per episode)",
    # The rollout's KV cache hands generate its own cache, which transformers refuses next to a cache_implementation.
    "cache_implementation": "the rollout keeps its own KV cache; set rollout_kv_cache=False to use TRL's generate "
    "with cache_implementation",
}
# Values of a refused field that are not an error besides TRL's default.
_ALSO_ACCEPTED = {
    # This class's own value, carried by a copy of an initialized config (`dataclasses.replace`, a dict of it).
    "max_completion_length": lambda cfg, value: value == cfg.max_new_tokens_per_turn,
    # Without the rollout KV cache every turn goes through TRL's generate, which takes it.
    "cache_implementation": lambda cfg, value: not cfg.rollout_kv_cache,
}
_TRL_DEFAULTS = {f.name: f.default for f in fields(GRPOConfig) if f.name in REFUSED_GRPO_FIELDS}
# Kept: TRL's meaning holds. The rollout generates each turn through TRL's generate path (`_generate_single_turn`:
# HF with TRL's GenerationConfig, continuous batching, or vLLM with its weight sync), or the KV-cached HF generate
# with a copy of that GenerationConfig; TRL keeps the sampler (groups of num_generations rows), the rewards and
# advantages (`env_reward` is the one reward function), the reference model, the loss and the logging.
KEPT_GRPO_FIELDS: tuple[str, ...] = (
    # Model loading and the reference model.
    "model_init_kwargs", "trust_remote_code", "router_aux_loss_coef", "disable_dropout", "cast_lm_head_to_fp32",
    "sync_ref_model", "ref_model_mixup_alpha", "ref_model_sync_steps",
    # Batches: TRL's RepeatSampler and generation batch; the rollout runs one generation batch at a time.
    "num_generations", "num_generations_eval", "shuffle_dataset", "pad_to_multiple_of", "generation_batch_size",
    "steps_per_generation",
    # Sampling, per turn (and `temperature` in the training forward too).
    "temperature", "top_p", "top_k", "min_p", "repetition_penalty", "generation_kwargs",
    # The rollout's ChatRenderer renders every turn with them.
    "chat_template_kwargs",
    # Generation backends (adapter.generation_model enters ZeRO-3 as TRL does).
    "ds3_gather_for_generation", "use_vllm", "vllm_mode", "vllm_model_impl", "vllm_enable_sleep_mode",
    "vllm_structured_outputs_regex", "vllm_server_base_url", "vllm_server_host", "vllm_server_port",
    "vllm_server_timeout", "vllm_group_port", "vllm_gpu_memory_utilization", "vllm_max_model_length",
    "vllm_tensor_parallel_size", "use_transformers_continuous_batching", "transformers_continuous_batching_config",
    "use_transformers_paged",
    # TRL's loss, advantages and importance sampling (the rollout passes vLLM's logprobs and the env mask).
    "beta", "num_iterations", "epsilon", "delta", "epsilon_high", "sapo_temperature_neg", "sapo_temperature_pos",
    "vespo_k_pos", "vespo_lambda_pos", "vespo_k_neg", "vespo_lambda_neg", "importance_sampling_level",
    "reward_weights", "multi_objective_aggregation", "scale_rewards", "loss_type", "top_entropy_quantile",
    "entropy_coef", "use_adaptive_entropy", "entropy_coef_min", "entropy_coef_max", "entropy_coef_delta",
    "entropy_target", "vllm_importance_sampling_correction", "vllm_importance_sampling_mode",
    "vllm_importance_sampling_clip_max", "vllm_importance_sampling_clip_min", "vllm_importance_sampling_cap",
    "off_policy_mask_threshold", "use_bias_correction_kl",
    # TRL's completion log: the prompt column is the row's task_id, the completion the decoded episode.
    "log_completions", "log_multimodal", "num_completions_to_print", "log_unique_prompts", "log_completions_hub_repo",
)


@dataclass
class MultiTurnGRPOConfig(GRPOConfig):
    # Budgets (`rollout_budget`). They replace TRL's `max_completion_length` (refused when set): TRL applies it to
    # each generate call, which here is one turn, so it is set from `max_new_tokens_per_turn`.
    max_turns: int = field(
        default=8,
        metadata={"help": "Agent turns per episode; an episode still running after this many is truncated. SinkFlex's "
                  "tau2 envs receive it as their own turn limit (so they grade the episode they end)."},
    )
    max_new_tokens_per_turn: int = field(
        default=256,
        metadata={"help": "Tokens the policy may sample in one turn (becomes TRL's `max_completion_length`)."},
    )
    max_episode_tokens: int = field(
        default=4096,
        metadata={
            "help": "Cap on an episode's whole token sequence (prompt, sampled and observation tokens); the "
            "episode is truncated before it would grow past it, which bounds the memory of the update."
        },
    )
    turn_truncation: str = field(
        default="end",
        metadata={
            "help": "What a turn that hits `max_new_tokens_per_turn` without an end-of-turn token does: 'end' "
            "truncates the episode; 'continue' closes the turn with an (unmasked-from-loss) end-of-turn token and "
            "sends the text to the env as the action."
        },
    )
    action_format: str = field(
        default="tools",
        metadata={
            "help": "'tools': the agent calls tools in its chat template's tool-call format, parsed by TRL's response "
            "parser; a template TRL cannot parse tool calls from (or that drops them when rendering) is an error at "
            "start. 'text': every agent turn is plain text and the prompt lists no tools (chosen explicitly)."
        },
    )
    mask_truncated_episodes: bool = field(
        default=False,
        metadata={"help": "Give episodes ended by a budget (not by the env or the user) no loss tokens at all."},
    )
    rollout_kv_cache: bool = field(
        default=True,
        metadata={
            "help": "HF generation without parameter sharding: keep each episode's KV cache across its turns and "
            "compute a group's shared reset prompt once (trainer/cached_generate.py); vLLM, FSDP and ZeRO-3 "
            "use TRL's batched generate."
        },
    )
    kv_cache_min_prompt_tokens: int = field(
        default=1024,
        metadata={"help": "Turns whose longest prompt is shorter use TRL's batched generate (cheaper for short "
                  "prompts, where re-reading the history costs less than prefilling each prompt on its own)."},
    )
    max_cached_tokens: int = field(
        default=1 << 20,
        metadata={"help": "Bound on the tokens held in rollout KV caches; past it an episode is prefilled again."},
    )
    # Update.
    pack_updates: bool = field(
        default=True,
        metadata={
            "help": "Padding-free updates: the policy, old and reference logprob passes run on rows that concatenate "
            "whole episodes (positions restarting per episode, so the attention gets a document mask) instead of "
            "TRL's padded [B, T] batch; the results go back to TRL's layout and TRL's loss is unchanged "
            "(trainer/packing.py). Used where the attention implementation has an exact packed path (sink_flex, "
            "eager, sdpa, flex_attention, flash_attention_2/3) and a one-time probe on the model confirms it; "
            "otherwise the update stays padded, with one log line."
        },
    )
    checkpoint_keeps_attention: bool = field(
        default=True,
        metadata={
            "help": "With activation checkpointing (non-reentrant): sink_flex attention keeps each layer's output and "
            "lse from the forward for the backward instead of computing them again in the recompute (exact; costs "
            "them per layer, linear in the tokens; modeling_sinkmoe/sink_flex/checkpointing.py). Other attention "
            "implementations are unaffected."
        },
    )
    share_prefixes: bool = field(
        default=True,
        metadata={
            "help": "With pack_updates and an attention that takes a prefix-tree mask (sink_flex): episodes sharing "
            "a prefix (a group's prompt, a system prompt every task has) are laid out as one prefix tree, so the "
            "shared tokens are computed once in the forward and backward; exact (trainer/packing.py)."
        },
    )
    max_packed_tokens: int | None = field(
        default=None,
        metadata={
            "help": "Token budget of one packed row. None: the largest prefix tree (without share_prefixes: the "
            "longest episode), never more tokens than TRL's padded batch. A prefix tree over budget is split "
            "into trees of fewer episodes; an episode longer than the budget gets a row of its own."
        },
    )
    dynamic_sampling: bool = field(
        default=False,
        metadata={
            "help": "DAPO's dynamic sampling (trainer/sampling.py): a training group whose rewards are all equal (no "
            "advantage) is rolled out again on another train task, drawn by how often that task's groups had mixed "
            "outcomes, up to `max_resample_rounds` times; a group still flat then gets no loss tokens."
        },
    )
    max_resample_rounds: int = field(
        default=2,
        metadata={"help": "With dynamic_sampling: extra rollout rounds per training batch, at most."},
    )
    oversample_groups: int = field(
        default=0,
        metadata={
            "help": "With dynamic_sampling: groups drawn as refills are and rolled out in the same pass as each "
            "training batch; those with signal replace its flat groups, so that most refills need no extra "
            "rollout round (DAPO over-samples likewise). Unused ones only count towards the task weights."
        },
    )
    success_threshold: float = field(
        default=1.0,
        metadata={"help": "An episode whose reward is at least this counts as a success (tau2 pass: 1.0)."},
    )
    # Environment.
    env_id: str | None = field(
        default=None,
        metadata={"help": "Gymnasium id used when no `env_factory` is passed, e.g. 'SinkFlex/Tau2Retail-v0'."},
    )
    env_kwargs: dict | str | None = field(
        default=None,
        metadata={
            "help": "Keyword arguments for `gymnasium.make(env_id, ...)`: domain, split, user simulator "
            "(`user='scripted'|'hf'|'openai'` and its settings). A JSON string is accepted. The turn limit of "
            "SinkFlex's tau2 envs is `max_turns`, not set here."
        },
    )
    env_timeout_s: float | None = field(
        default=120.0,
        metadata={
            "help": "Seconds an env `reset`/`step` may take before its episode ends with reason 'env_timeout' "
            "(the env is then dropped from the pool), on top of the time the env says its user simulator may take "
            "(`user_time_limit_s`: an endpoint user's timeout times its attempts). None waits forever."
        },
    )
    env_workers: int = field(
        default=8,
        metadata={"help": "Threads that step envs concurrently (user simulators calling an LLM are I/O bound)."},
    )
    # Logging.
    log_episodes_steps: int = field(
        default=10,
        metadata={"help": "Write every episode of every N-th step to `output_dir/episodes.jsonl`; 0 disables it."},
    )
    reward_window: int = field(
        default=256,
        metadata={"help": "Episodes in the rolling mean of raw rewards (the trajectory reward proxy)."},
    )

    # Inherited fields whose defaults become the paper's objective.
    loss_type: str = field(default="dapo", metadata={"help": "GRPOConfig.loss_type; 'dapo' is the paper's."})
    importance_sampling_level: str = field(default="token", metadata={"help": "GRPOConfig field; paper: 'token'."})
    use_bias_correction_kl: bool = field(default=False, metadata={"help": "GRPOConfig field; paper: False."})
    scale_rewards: str = field(default="group", metadata={"help": "GRPOConfig field; paper: 'group' (R-mean)/std."})
    router_aux_loss_coef: float | None = field(
        default=0.0, metadata={"help": "GRPOConfig field; 0.0 keeps the MoE load-balancing term out (paper)."}
    )
    bf16: bool | None = field(
        default=None,
        metadata={
            "help": "bf16 mixed precision. None: on when a CUDA device is used, off on CPU (TRL's default, on, "
            "makes CPU autocast bf16: slower on most CPUs and too coarse for the loss and KL)."
        },
    )
    num_generations_eval: int | None = field(
        default=1, metadata={"help": "GRPOConfig field; 1 makes evaluation the validation reward mean@1."}
    )

    def __post_init__(self):
        self._refuse_replaced_grpo_settings()
        if isinstance(self.env_kwargs, str):
            self.env_kwargs = json.loads(self.env_kwargs)
        self.env_kwargs = dict(self.env_kwargs or {})
        self.rollout_budget.env_kwargs(self.env_id, self.env_kwargs)  # the budget's own checks, and env_kwargs'
        if self.action_format not in ACTION_FORMATS:
            raise ValueError(f"action_format must be one of {ACTION_FORMATS}, got {self.action_format!r}")
        if self.max_packed_tokens is not None and self.max_packed_tokens < 1:
            raise ValueError(f"max_packed_tokens must be >= 1 or None, got {self.max_packed_tokens}")
        if self.max_resample_rounds < 0:
            raise ValueError(f"max_resample_rounds must be >= 0, got {self.max_resample_rounds}")
        if self.oversample_groups < 0 or (self.oversample_groups and not self.dynamic_sampling):
            raise ValueError(f"oversample_groups must be >= 0 and needs dynamic_sampling, got {self.oversample_groups}"
                             f" with dynamic_sampling={self.dynamic_sampling}")
        if self.log_episodes_steps < 0 or self.reward_window < 1:
            raise ValueError("log_episodes_steps must be >= 0 and reward_window >= 1")
        if self.remove_unused_columns:
            raise ValueError("remove_unused_columns must be False: whole dataset rows are passed to env.reset().")
        self.max_completion_length = self.max_new_tokens_per_turn
        # TRL's base config still defaults the deprecated `gradient_checkpointing` (True), which makes transformers
        # warn on every construction; resolve the alias as transformers would, without the warning.
        if self.activation_checkpointing is None and self.gradient_checkpointing is not None:
            self.activation_checkpointing = self.gradient_checkpointing
        if self.bf16 is None:
            self.bf16 = not self.fp16 and not self.use_cpu and torch.cuda.is_available()
        super().__post_init__()
        local = self.per_device_train_batch_size * self.steps_per_generation
        if self.dynamic_sampling and local % self.num_generations:
            raise ValueError(f"dynamic_sampling refills whole groups on each process: per_device_train_batch_size x "
                             f"steps_per_generation ({local}) must be a multiple of num_generations "
                             f"({self.num_generations})")

    @property
    def rollout_budget(self) -> RolloutBudget:
        """The rollout's bounds, from this config's budget fields (validated by `RolloutBudget`)."""
        return RolloutBudget(self.max_turns, self.max_new_tokens_per_turn, self.max_episode_tokens,
                             self.turn_truncation, self.env_timeout_s, self.env_workers)

    def _refuse_replaced_grpo_settings(self) -> None:
        """One ValueError naming every REFUSED_GRPO_FIELDS field set here, so a run never silently ignores one."""
        refused = [f"{name}={getattr(self, name)!r} ({instead})" for name, instead in REFUSED_GRPO_FIELDS.items()
                   if not self._accepts(name, getattr(self, name))]
        if refused:
            raise ValueError("MultiTurnGRPOConfig does not take these GRPOConfig settings, which the multi-turn "
                             "rollout replaces: " + "; ".join(refused))

    def _accepts(self, name: str, value) -> bool:
        accepted = _ALSO_ACCEPTED.get(name)
        return value == _TRL_DEFAULTS[name] or (accepted is not None and accepted(self, value))
