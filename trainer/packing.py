"""Padding-free GRPO updates: the policy, old and reference logprob passes run on rows of whole episodes.

TRL scores a `[B, P + C]` batch (prompts left-padded to the longest prompt, completions right-padded to the longest
completion), so a batch that mixes 1K- and 8K-token episodes spends most of its update on padding. Here each
episode's real tokens (its contiguous `attention_mask` run) are concatenated into rows of at most a token budget
(first-fit decreasing), with position ids restarting at 0 per episode and no attention mask. transformers then
derives a document mask from the positions (`find_packed_sequence_indices`): causal, sliding window and sink_flex's
visible prefix per document, no attention across documents. Each row runs through the model's TRL fused LM head
(temperature included) on its own, and the per-token logprobs (and entropies) are scattered back into TRL's
`[B, C]` completion layout, with TRL's zeros where it scores nothing, so TRL's loss is unchanged.

Labels: a token is scored where TRL scores it (completion columns), except the first token of a document, which
has no previous token in its document (TRL scores it only for an episode with an empty prompt, from a padding
token; episodes always have a prompt). The MoE load-balancing loss, when TRL asks for it, is computed over the
router logits of all rows together, which are exactly the real tokens TRL's attention-masked version counts.

Where packing is exact: attention implementations that turn restarting positions into a document mask or varlen
kernels (`PACKED_ATTENTION`), confirmed once per model by a probe (a row of two documents must give the second one
the logprobs it has alone). Anything else keeps TRL's padded forward, with one log line. Every process makes the
same number of forward calls (rows are topped up with 2-token dummy rows that score nothing), since FSDP/ZeRO-3
forwards are collective and DDP broadcasts buffers in forward.

On CPU the backward hands glibc's free heap pages back to the OS at each decoder layer of each row
(`heap_released_in_backward`), without which a row's freed mid-size activations stay resident.

This module plans rows and moves tensors; calling the model is `trainer.adapter.PackedForward`'s job.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from transformers.modeling_layers import GradientCheckpointingLayer
from transformers.models.mixtral.modeling_mixtral import load_balancing_loss_func

logger = logging.getLogger(__name__)

IGNORE = -100
# Attention implementations with an exact packed path in transformers 5 (document mask from position ids, or
# flash varlen) plus ours; the probe still checks each model.
PACKED_ATTENTION = frozenset(
    {"sink_flex", "eager", "sdpa", "flex_attention", "flash_attention_2", "flash_attention_3"}
)
PROBE_TOKENS = 16  # per probe document
# Rows whose [tokens, hidden] fp32 activations reach this size hand free heap pages back in the backward (see
# `heap_released_in_backward`); below it the activations are small and re-faulting the released pages costs more
# (measured: 2K-token rows of gpt-oss-small, hidden 256, 2 MiB: +13% time for -0.15 GB; 4K rows: no time cost).
RELEASE_MIN_BYTES = 4 << 20
PROBE_TOLERANCE = {True: 1e-4, False: 5e-2}  # max |logprob difference|, fp32 vs reduced precision


@functools.cache
def _malloc_trim():
    libc = ctypes.util.find_library("c")
    return getattr(ctypes.CDLL(libc), "malloc_trim", None) if libc else None


def release_free_heap(*_) -> None:
    """Hand the allocator's free heap pages back to the OS (glibc's `malloc_trim`; a no-op elsewhere). Takes and
    ignores hook arguments."""
    if (trim := _malloc_trim()) is not None:
        trim(0)


@contextlib.contextmanager
def heap_released_in_backward(model: torch.nn.Module):
    """While active, each decoder layer (transformers' `GradientCheckpointingLayer`) that runs with grad gets a hook
    on its output that hands free heap pages back to the OS when the backward reaches the layer. For CPU rows of
    at least `RELEASE_MIN_BYTES` of activations.

    Why: glibc raises its mmap threshold (up to 32 MiB) as large blocks are freed, so afterwards a row's mid-size
    activations (8-16 MiB at 8-16K tokens) come from the heap, and the freed ones stay resident between the
    long-lived ones (TRL's padded batch has fewer, larger, mmapped blocks). Measured back to back (gpt-oss-small,
    one GRPO step of an 8K-token episode pair, activation checkpointing): peak RSS 1.21-1.22 GB / 18.8-19.4 s
    without, 0.76-0.80 GB / 19.6-23.4 s with this; also releasing before each layer's forward: 0.66-0.69 GB /
    22.2-22.6 s, not worth its time. TRL's padded step: 1.26 GB.
    """

    def on_output(module, args, output):
        out = output[0] if isinstance(output, tuple) else output
        if isinstance(out, torch.Tensor) and out.requires_grad:
            out.register_hook(release_free_heap)

    layers = [m for m in model.modules() if isinstance(m, GradientCheckpointingLayer)]
    handles = [m.register_forward_hook(on_output) for m in layers]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def plan_rows(lengths: Sequence[int], budget: int) -> list[list[int]]:
    """Sample indices per row, first-fit decreasing: each row holds at most `budget` tokens, except that an episode
    longer than the budget gets a row of its own. Zero-length samples are left out. Deterministic (ties by index)."""
    if budget < 1:
        raise ValueError(f"the packing budget must be >= 1 token, got {budget}")
    rows: list[list[int]] = []
    room: list[int] = []
    for i in sorted((i for i, n in enumerate(lengths) if n > 0), key=lambda i: (-lengths[i], i)):
        fits = next((r for r, free in enumerate(room) if lengths[i] <= free), None)
        if fits is None:
            rows.append([i])
            room.append(budget - lengths[i])  # negative for an oversized episode: nothing joins it
        else:
            rows[fits].append(i)
            room[fits] -= lengths[i]
    return rows


def real_spans(attention_mask: torch.Tensor) -> tuple[list[int], list[int]] | None:
    """`(starts, lengths)` of each row's real tokens, or None when some row's real tokens are not contiguous."""
    width = attention_mask.shape[1]
    real = attention_mask.bool()
    index = torch.arange(width, device=real.device)
    start = torch.where(real, index, width).amin(1)
    end = torch.where(real, index + 1, 0).amax(1)
    lengths = real.sum(1)
    if not bool((lengths == (end - start).clamp_min(0)).all()):
        return None
    return torch.where(lengths > 0, start, 0).tolist(), lengths.tolist()


@dataclass
class Row:
    """One packed row: model inputs `[1, L]` and where its scored outputs go."""

    input_ids: torch.Tensor
    position_ids: torch.Tensor
    labels: torch.Tensor
    src: torch.Tensor  # indices into the row's shifted outputs ([L - 1]: output t scores token t + 1)
    dst: torch.Tensor  # flat indices into TRL's [B * C] completion layout
    real: bool = True  # False for the dummy rows that even out forward calls across processes


def build_row(input_ids: torch.Tensor, samples: list[int], starts: list[int], lengths: list[int],
              logits_to_keep: int) -> Row:
    """Concatenate the real tokens of `samples`; label the completion columns except each document's first token."""
    prompt_width = input_ids.shape[1] - logits_to_keep
    device = input_ids.device
    ids, positions, columns, owners = [], [], [], []
    for i in samples:
        s, n = starts[i], lengths[i]
        ids.append(input_ids[i, s : s + n])
        positions.append(torch.arange(n, device=device))
        columns.append(torch.arange(s, s + n, device=device))
        owners.append(torch.full((n,), i, device=device))
    ids, positions, columns, owners = (torch.cat(t) for t in (ids, positions, columns, owners))
    scored = (columns >= prompt_width) & (positions > 0)
    labels = torch.where(scored, ids, IGNORE)
    target = scored.nonzero().squeeze(1)
    dst = owners[target] * logits_to_keep + columns[target] - prompt_width
    return Row(ids[None], positions[None], labels[None], target - 1, dst)


def dummy_row(input_ids: torch.Tensor) -> Row:
    """Two tokens that score nothing: the forward call a process makes when it has fewer rows than another."""
    ids = input_ids[:1, :2] if input_ids.shape[1] >= 2 else input_ids[:1, :1].repeat(1, 2)
    empty = torch.zeros(0, dtype=torch.long, device=input_ids.device)
    return Row(ids, torch.arange(2, device=ids.device)[None], torch.full_like(ids, IGNORE), empty, empty, real=False)


def scatter(rows: list[Row], values: list[torch.Tensor], batch_size: int, logits_to_keep: int) -> torch.Tensor:
    """The rows' outputs (`[1, L - 1]` each) at their `[B, C]` places, 0 elsewhere (as TRL's fused head leaves
    unscored positions). Differentiable, and connected to every row's graph (dummy rows contribute 0)."""
    flat = values[0].new_zeros(batch_size * logits_to_keep)
    dst = torch.cat([row.dst for row in rows])
    flat = flat.index_put((dst,), torch.cat([v[0, row.src] for row, v in zip(rows, values, strict=True)]))
    if flat.requires_grad:  # dummy rows must reach the backward too (FSDP's per-forward backward hooks)
        dummies = [v.sum() for row, v in zip(rows, values, strict=True) if not row.real]
        if dummies:
            flat = flat + 0.0 * torch.stack(dummies).sum()
    return flat.view(batch_size, logits_to_keep)


def aux_loss(router_logits: list[tuple[torch.Tensor, ...]], config) -> torch.Tensor:
    """The load-balancing loss over all rows' tokens (per layer, rows concatenated), as TRL's fused head computes it
    for one padded batch with its attention mask."""
    layers = tuple(torch.cat(per_layer) for per_layer in zip(*router_logits, strict=True))
    return load_balancing_loss_func(layers, config.num_experts, config.num_experts_per_tok, None)


@dataclass
class RowOutput:
    log_probs: torch.Tensor  # [1, L - 1]
    entropy: torch.Tensor | None
    router_logits: tuple[torch.Tensor, ...] | None


class UpdatePacker:
    """Packs the logprob passes of a trainer; keeps its one-time decisions (probe results) and log lines.

    `forward` objects (see `trainer.adapter.PackedForward`) provide: `__call__(input_ids, position_ids, labels)
    -> RowOutput`, `key` (one per model), `module` (the causal LM), `attn_implementation`, `fp32`, `config` (the
    text config), `entropy` / `router_logits` (what TRL asked for) and `global_max(values)` (element-wise max over
    processes).
    """

    def __init__(self, max_packed_tokens: int | None = None):
        if max_packed_tokens is not None and max_packed_tokens < 1:
            raise ValueError(f"max_packed_tokens must be >= 1 or None, got {max_packed_tokens}")
        self.max_packed_tokens = max_packed_tokens
        self.probed: dict[int, bool] = {}
        self._said: set[str] = set()
        self.last_rows: list[list[int]] = []  # the latest plan (tests and benchmarks read it)

    def once(self, key: str, message: str, *args, level: int = logging.WARNING) -> None:
        if key not in self._said:
            self._said.add(key)
            logger.log(level, message, *args)

    def logps(self, forward, input_ids: torch.Tensor, attention_mask: torch.Tensor, logits_to_keep: int):
        """TRL's `(logps [B, C], entropies [B, C] | None, aux_loss | None)`, or None: use the padded forward."""
        if forward.attn_implementation not in PACKED_ATTENTION:
            self.once(f"attn:{forward.attn_implementation}", "pack_updates: attention %r has no exact packed path; "
                      "updates stay padded", forward.attn_implementation)
            return None
        if not self._verified(forward, input_ids, attention_mask):
            return None
        spans = real_spans(attention_mask)
        rows = [] if spans is None else plan_rows(spans[1], self._budget(spans[1]))
        holes, n_rows = forward.global_max([int(spans is None), len(rows)])
        if holes:  # every process falls back together: the padded forward makes other calls
            self.once("holes", "pack_updates: an attention_mask with holes (not one run of real tokens per row); "
                      "that batch stays padded")
            return None
        self.last_rows = rows
        self._describe(rows, spans[1], input_ids.shape)
        starts, lengths = spans
        built = [build_row(input_ids, r, starts, lengths, logits_to_keep) for r in rows]
        built += [dummy_row(input_ids) for _ in range(n_rows - len(rows))]
        return self._run(forward, built, input_ids.shape[0], logits_to_keep)

    def _run(self, forward, rows: list[Row], batch_size: int, logits_to_keep: int):
        longest = max(row.input_ids.shape[1] for row in rows)
        release = rows[0].input_ids.device.type == "cpu" and longest * forward.config.hidden_size * 4 >= \
            RELEASE_MIN_BYTES
        with heap_released_in_backward(forward.module) if release else contextlib.nullcontext():
            outputs = [forward(row.input_ids, row.position_ids, row.labels) for row in rows]
        logps = scatter(rows, [o.log_probs for o in outputs], batch_size, logits_to_keep)
        if release and logps.requires_grad:
            logps.register_hook(release_free_heap)  # runs when the backward reaches the rows
        entropies = None
        if forward.entropy:
            entropies = scatter(rows, [o.entropy for o in outputs], batch_size, logits_to_keep)
        aux = None
        if forward.router_logits:
            aux = aux_loss([o.router_logits for row, o in zip(rows, outputs, strict=True) if row.real], forward.config)
        return logps, entropies, aux

    def _budget(self, lengths: list[int]) -> int:
        longest = max(lengths)
        budget = self.max_packed_tokens or longest
        if longest > budget:
            self.once("oversized", "pack_updates: an episode of %d tokens exceeds max_packed_tokens=%d; each such "
                      "episode gets a row of its own", longest, budget)
        return budget

    def _describe(self, rows: list[list[int]], lengths: list[int], shape: torch.Size) -> None:
        self.once("first", "pack_updates: %d episodes (%d tokens) in %d rows, instead of %d x %d = %d padded",
                  len(lengths), sum(lengths), len(rows), shape[0], shape[1], shape[0] * shape[1], level=logging.INFO)

    def _verified(self, forward, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> bool:
        if forward.key not in self.probed:
            error = probe(forward, input_ids[attention_mask.bool()])
            ok = error <= PROBE_TOLERANCE[forward.fp32]
            self.probed[forward.key] = not forward.global_max([int(not ok)])[0]
            if not self.probed[forward.key]:
                self.once(f"probe:{forward.key}", "pack_updates: in a packed probe row the second document's "
                          "logprobs moved by %.2e against it alone (attention crossed documents?); this model's "
                          "updates stay padded", error)
        return self.probed[forward.key]


@torch.no_grad()
def probe(forward, tokens: torch.Tensor) -> float:
    """Max |logprob difference| of a document packed after another vs the same document alone (0 if there are too
    few tokens to probe). Runs two no-grad forwards; every process runs it at the same call."""
    if tokens.numel() == 0:
        return 0.0
    n = min(PROBE_TOKENS, tokens.numel() // 2)
    if n < 2:
        n, tokens = 2, tokens[:1].repeat(4)
    first, second = tokens[:n], tokens[n : 2 * n]
    positions = torch.arange(n, device=tokens.device)
    labels = torch.cat([positions.new_tensor([IGNORE]), second[1:]])
    packed = forward(torch.cat([first, second])[None], torch.cat([positions, positions])[None],
                     torch.cat([torch.full_like(first, IGNORE), labels])[None])
    alone = forward(second[None], positions[None], labels[None])
    return (packed.log_probs[0, n:].float() - alone.log_probs[0].float()).abs().max().item()
