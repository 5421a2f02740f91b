"""Every touch of TRL internals, in one place. Written for TRL 1.16 (`trl>=1.16,<1.17` in pyproject).

The trainer plugs into GRPOTrainer through its public (experimental) `rollout_func` hook, whose output contract is
`prompt_ids`, `completion_ids`, `logprobs` and the optional per-token `env_mask`, which TRL turns into its `tool_mask`
(0 = not sampled by the policy, kept out of the loss). What is private, and may move in another TRL minor:

- `GRPOTrainer._generate_and_score_completions(inputs)`: overridden to keep the raw dataset rows (env reset
  options) for the rollout, since `rollout_func` only receives the prompts;
- `GRPOTrainer._generate_single_turn(prompt_ids, images, multimodal_fields, num_generations)`: one batched
  single-turn generate (HF `generate`, continuous batching, or vLLM server/colocate, with weight sync);
- `GRPOTrainer._tokenizer`, `.eos_token_ids`, `._metrics[mode][name]` (lists averaged at each log);
- for the KV-cached HF generation (`trainer/cached_generate.py`): `.generation_config`, `.generation_kwargs`,
  `._dist` (`summon_full_params`, `is_zero3`), `.use_vllm`, `.use_transformers_continuous_batching`, and
  `trl.models.utils.unwrap_model_for_generation`, entered as `_generate_single_turn` enters them;
- the batch keys `_compute_loss` reads: `prompt_ids`/`prompt_mask` (left-padded), `completion_ids`/
  `completion_mask` (right-padded), `tool_mask`, `advantages`, `old_per_token_logps`, `ref_per_token_logps`;
- for packed SFT (`SFTHooks`): `SFTTrainer.compute_loss` (overridden), `.aux_loss_enabled`,
  `.router_aux_loss_coef`, `._total_train_tokens` and the fused LM head SFTTrainer patches onto its model;
- for both, the tiles of TRL's fused LM head (`fit_lm_head_tile`): `trl.kernels.chunked_logprob.TOKEN_CHUNK_SIZE`,
  `._use_triton` and `trl.trainer.utils._CHUNKED_LOGPROB_CHUNK_SIZE`;
- for packed updates (`trainer/packing.py`): `GRPOTrainer._get_per_token_logps_and_entropies(model, input_ids,
  attention_mask, logits_to_keep, batch_size, compute_entropy, compute_aux_loss, **multimodal)`, overridden (the
  policy, old and reference passes all go through it), and the fused LM head TRL patches onto the policy and the
  reference model (`model(..., labels=..., fused_lm_head=True)` -> `.log_probs`, `.entropy`; it runs the backbone
  `base_model` with `use_cache=False`), under `.accelerator.autocast()`.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from functools import partial
from typing import Any

import torch
import trl
from trl.kernels import chunked_logprob
from trl.trainer import utils as trl_utils

from trainer.packing import PackedForward, Row, global_max

TRL_VERSION = "1.16"
if not trl.__version__.startswith(TRL_VERSION + "."):
    warnings.warn(f"trainer/adapter.py was written for TRL {TRL_VERSION}.x; found {trl.__version__}", stacklevel=2)


class GRPOHooks:
    """Mixin placed before `trl.GRPOTrainer` in the MRO: overrides of its private hooks."""

    def _generate_and_score_completions(self, inputs: list[dict[str, Any]]) -> dict[str, Any]:
        self._rollout_rows = [dict(row) for row in inputs]
        # TRL reads `prompt` (for its completion log and the conversational check); rows need not have one. A
        # string keeps TRL on its plain-decode path, so it never parses a whole multi-turn completion as one reply.
        proxies = [{**row, "prompt": str(row.get("task_id", i))} for i, row in enumerate(inputs)]
        return super()._generate_and_score_completions(proxies)

    def _get_per_token_logps_and_entropies(self, model, input_ids, attention_mask, logits_to_keep, batch_size=None,
                                           compute_entropy=False, compute_aux_loss=False, **multimodal):
        """Packed rows (`trainer/packing.py`) where `self.update_packer` takes the call; TRL's padded forward in
        chunks of `batch_size` otherwise (packed rows are the chunks then). Multimodal inputs stay padded."""
        packer = getattr(self, "update_packer", None)
        if packer is not None and all(v is None for v in multimodal.values()):
            forward = packed_forward(self, model, compute_entropy, compute_aux_loss)
            out = packer.logps(forward, input_ids, attention_mask, logits_to_keep)
            if out is not None:
                return out
        return super()._get_per_token_logps_and_entropies(
            model, input_ids, attention_mask, logits_to_keep, batch_size=batch_size, compute_entropy=compute_entropy,
            compute_aux_loss=compute_aux_loss, **multimodal)


class SFTHooks:
    """Mixin placed before `trl.SFTTrainer` in the MRO: its training loss computed on packed rows
    (`trainer/packing.py`, the GRPO update's forward: episodes that share a prefix compute it once) when
    `self.update_packer` is set. The loss is TRL's own, token for token: minus the log-probs of the label tokens,
    summed and divided by `num_items_in_batch`, plus the weighted MoE load-balancing loss. Evaluation, a batch the
    packer declines and everything else stay TRL's padded forward.

    Private SFTTrainer names used: `aux_loss_enabled`, `router_aux_loss_coef`, `_metrics`, `_total_train_tokens`.
    """

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        packer = getattr(self, "update_packer", None)
        if packer is None or return_outputs or not model.training or inputs.get("attention_mask") is None:
            return super().compute_loss(model, inputs, return_outputs=return_outputs,
                                        num_items_in_batch=num_items_in_batch)
        input_ids, labels = inputs["input_ids"], inputs["labels"]
        forward = packed_forward(self, model, entropy=False, router_logits=self.aux_loss_enabled)
        out = packer.logps(forward, input_ids, inputs["attention_mask"], input_ids.shape[1])
        if out is None:
            return super().compute_loss(model, inputs, return_outputs=False, num_items_in_batch=num_items_in_batch)
        logps, _, aux = out  # logps[b, c]: token c given the tokens before it (0 where nothing scores it)
        targets = labels != -100
        targets[:, 0] = False  # as TRL's shifted labels: a row's first column is never a next-token target
        num_tokens = targets.sum() if num_items_in_batch is None else num_items_in_batch
        loss = -(logps * targets).sum() / torch.as_tensor(num_tokens).clamp(min=1)
        if self.args.average_tokens_across_devices and num_items_in_batch is not None:
            loss = loss * self.accelerator.num_processes  # DDP averages gradients; num_items counts every rank
        if aux is not None:
            steps = self.current_gradient_accumulation_steps if num_items_in_batch is not None else 1
            loss = loss + self.router_aux_loss_coef * aux / steps
            self._metrics["train"]["aux_loss"].append(self.accelerator.gather_for_metrics(aux.detach()).mean().item())
        self._total_train_tokens += self.accelerator.gather_for_metrics(inputs["attention_mask"].sum()).sum().item()
        self._metrics["train"]["num_tokens"] = [self._total_train_tokens]
        return loss


def packed_forward(trainer, model, entropy: bool, router_logits: bool) -> PackedForward:
    """`trainer.packing.PackedForward` for `model`, its rows run through TRL's fused LM head (temperature, fp32 head
    cast) under the trainer's autocast: `model(..., labels=..., fused_lm_head=True)` -> `.log_probs`, `.entropy`."""
    accelerator = trainer.accelerator
    unwrapped = accelerator.unwrap_model(model)
    causal_lm = unwrapped.get_base_model() if hasattr(unwrapped, "get_base_model") else unwrapped
    fp32 = next(causal_lm.parameters()).dtype == torch.float32 and accelerator.mixed_precision == "no"

    def fused_head(row: Row, **kwargs) -> tuple[torch.Tensor, torch.Tensor | None]:
        with accelerator.autocast():
            out = model(input_ids=row.input_ids, position_ids=row.position_ids, labels=row.labels,
                        fused_lm_head=True, **kwargs)
        return out.log_probs, out.entropy

    return PackedForward(causal_lm, fused_head, entropy, router_logits, fp32, partial(global_max, accelerator))


def current_rows(trainer) -> list[dict[str, Any]]:
    """The dataset rows of the batch being generated (set by `GRPOHooks`)."""
    return trainer._rollout_rows


def generate(trainer, prompts: list[list[int]]) -> tuple[list[list[int]], list[list[float]] | None]:
    """One batched generate of one turn per prompt: `(sampled ids incl. the stop token, sampling logprobs | None)`."""
    return trainer._generate_single_turn(prompts, None, {}, num_generations=1)


@contextlib.contextmanager
def generation_model(trainer):
    """The model to call `generate` on, entered exactly as TRL's HF path enters it (unwrapped from DDP, ZeRO-3
    parameters gathered, the trainer's generation kwargs in force, FSDP parameters summoned)."""
    from trl.models.utils import unwrap_model_for_generation

    with (
        unwrap_model_for_generation(
            trainer.model_wrapped, trainer.accelerator, gather_deepspeed3_params=trainer.args.ds3_gather_for_generation,
            generation_kwargs=trainer.generation_kwargs,
            gradient_checkpointing_kwargs=trainer.args.gradient_checkpointing_kwargs,
        ) as model,
        trainer._dist.summon_full_params(trainer.model_wrapped, recurse=False),
    ):
        yield model


def generation_config(trainer):
    """TRL's GenerationConfig for the HF path (sampling settings, max_completion_length, every eos id)."""
    return trainer.generation_config


def hf_generation_is_local(trainer) -> bool:
    """True when a `generate` call involves this process only: HF path, no parameter sharding, no vLLM."""
    sharded = trainer.is_fsdp_enabled or trainer._dist.is_zero3
    return not (trainer.use_vllm or trainer.use_transformers_continuous_batching or sharded)


def tokenizer(trainer):
    return trainer._tokenizer


def end_of_turn_ids(trainer) -> list[int]:
    return list(trainer.eos_token_ids)


def mode(trainer) -> str:
    return "train" if trainer.model.training else "eval"


def log_metric(trainer, name: str, value: float, mode_: str | None = None) -> None:
    """Add a value to TRL's metric buffer; it is averaged and sent to `report_to` at the next log."""
    trainer._metrics[mode_ or mode(trainer)][name].append(float(value))


def rollout_output(prompt_ids, completion_ids, env_mask, logprobs, **extra) -> dict[str, Any]:
    """The dict `rollout_func` must return; `extra` (one value per rollout) is passed to the reward functions."""
    return {"prompt_ids": prompt_ids, "completion_ids": completion_ids, "logprobs": logprobs, "env_mask": env_mask, **extra}


def scored_sequences(batch: dict[str, Any]) -> list[tuple[list[int], list[int]]]:
    """`(token ids, loss mask)` per row of a batch given to `_compute_loss`, with TRL's padding removed."""
    out = []
    loss_mask = batch["completion_mask"] * batch.get("tool_mask", torch.ones_like(batch["completion_mask"]))
    for p, pm, c, cm, lm in zip(batch["prompt_ids"], batch["prompt_mask"], batch["completion_ids"],
                                batch["completion_mask"], loss_mask, strict=True):
        ids = p[pm.bool()].tolist() + c[cm.bool()].tolist()
        mask = [0] * int(pm.sum()) + lm[cm.bool()].tolist()
        out.append((ids, [int(m) for m in mask]))
    return out


class _DropUnscoredWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "All reward functions returned None" not in record.getMessage()


def silence_unscored_warning() -> None:
    """TRL warns, in several lines per completion, when every reward function returned None: here that is an
    episode an infrastructure fault ended, which the rollout worker has already reported in one line."""
    grpo_logger = logging.getLogger("trl.trainer.grpo_trainer")
    if not any(isinstance(f, _DropUnscoredWarning) for f in grpo_logger.filters):
        grpo_logger.addFilter(_DropUnscoredWarning())


# Elements of one [tokens, vocabulary chunk] tile of TRL's fused LM head without Triton: 8 MB in fp32.
LM_HEAD_TILE_ELEMENTS = 2**21
_TRL_TILE_TOKENS = chunked_logprob.TOKEN_CHUNK_SIZE


def lm_head_tile_tokens(vocab: int) -> int:
    """Tokens of a fused-LM-head tile on a device without Triton: about `LM_HEAD_TILE_ELEMENTS` logits, within
    256..4096 tokens. `benchmarks/lm_head_tiles.py`, 8K tokens of a 49K vocabulary: TRL's 4096-token tiles 4.77 GB
    in 33.6 s, 256-token tiles 0.43 GB in 32.1 s, 64-token tiles 0.25 GB but slower (34.8 s)."""
    width = min(vocab, trl_utils._CHUNKED_LOGPROB_CHUNK_SIZE)
    return max(256, min(_TRL_TILE_TOKENS, LM_HEAD_TILE_ELEMENTS // width))


def fit_lm_head_tile(model, device: torch.device) -> None:
    """Shrink the token side of TRL's fused-LM-head tiles on devices without Triton (CPU) to
    `lm_head_tile_tokens(vocab)`.

    TRL scores [TOKEN_CHUNK_SIZE (4096), min(vocab, 32768)] tiles of logits. Triton folds a tile in one kernel,
    but TRL's torch fallback holds about seven fp32 temporaries of the tile at once in backward: 0.24 GB for
    gpt-oss-small's 2K vocabulary (seen in a profile of its GRPO step on 2 x 8K tokens), 4.8 GB at 8K tokens of a
    49K one (SmolLM2's). The tile size changes only how the same sums are cut: the results agree up to rounding.
    TRL reads the constant at call time, so this module-wide setting serves every fused head in the process; the
    last model fitted sets it. The trainers and `recipes/sft_warmstart.py` (for TRL's own SFTTrainer) call it.
    """
    if not chunked_logprob._use_triton(device):
        chunked_logprob.TOKEN_CHUNK_SIZE = lm_head_tile_tokens(model.get_output_embeddings().weight.shape[0])
