"""FlexAttention kernel of ``sink_flex``: one compiled region per process, cached block tables, the sink as a key.

Three ideas keep the CUDA path fused, exact and free of recompiles:

* **The sink is one extra key.** K and V get one zero row at local index ``kv_len``; a score_mod sets that key's
  score to ``s_h`` and the mask_mod makes it visible to every query. FlexAttention's own fp32 softmax then includes
  the sink, so ``O = sum_j exp(s_j) v_j / (sum_j exp(s_j) + exp(s_h))`` is computed in fp32 inside the kernel and
  rounded once, to the q/k/v dtype (flex has no fp32-output option, and rescaling its already rounded output would
  round twice). The sink logits reach the kernel as an fp32 captured buffer and get their gradient from flex.
* **The mask is data, not code.** There is one mask_mod, written inside the compiled region; everything that varies
  between calls (offsets, window, prefix, lengths, sink position, and key padding as a per-row ``[start, end)``
  interval of real keys) is read from two small int tensors. Full layers use a window larger than any position.
  Padded and unpadded batches, sliding and full layers therefore trace to the same graph, and lengths are dynamic
  (``dynamic=True``, duck sizing off so that, e.g., batch 2 and 2 KV heads are not tied).
* **Block tables are cached by shape.** The ``[1, 1, ...]`` (batch/head-broadcast) tables come from
  :func:`.blocks.tile_kinds` and are cached process-wide by lengths, offsets, window, prefix,
  sink and a "maybe padded" flag: a padded batch demotes fully visible tiles to partial (the mask_mod then applies
  the per-row interval), so it reuses the tables of the next padded batch of the same length instead of rebuilding.

What stays outside the single structure, each a known variant: unrecognized mask functions from transformers
(packed sequences, custom overlays) and padding with holes are AND-ed in as an ``extra`` mask_mod; user-supplied
BlockMasks bring their own tables and block sizes (``(q_block, kv_block)``, not necessarily square).

The graphs of the region. It is process-wide, so every model in the process adds to one count. :class:`GraphKey`
(:func:`graph_key`) names what a graph is keyed by, in one place, which the emulated-compile test reads too:

* grad mode x ``requires_grad`` of q/k/v/sinks: a trained model gives 2 (training; ``no_grad`` rollout and scoring,
  where only the sink parameter requires grad), a frozen reference model 1 more (nothing requires grad).
  Non-reentrant gradient checkpointing recomputes with the training pattern and adds none. Fixed per model, so a
  factor of 1 each: dtype, device, head counts (``enable_gqa``), ``scale``, the q/k/v stride layout.
* batch 1 vs batch > 1 (dynamo's 0/1 size specialization): 2.
* lengths, through sizes dynamo specializes at 1: ``q_len == 1`` (a decode step, which reaches flex only when the
  kernel is forced: ``auto`` decodes on the blockwise kernel), and the block counts ``n_q == 1`` (q_len <= 128) and
  ``n_kv == 1`` (kv_len + sink slot <= 128). Keys include the queries, so ``n_kv == 1`` implies ``n_q == 1``, but
  with a KV cache ``n_q == 1`` comes with either ``n_kv`` (a 40-token turn after a 150-token prompt: n_kv 2 on full
  layers, n_kv 1 on a sliding cache of window 8, whose layer keeps 7 + 40 keys). Inductor adds the guard
  ``q_len < 128`` (:func:`inductor_split`: flex-decoding or the flex kernel), which splits ``n_q == 1``. Classes:
  {q_len 1, n_kv 1}, {q_len 1, n_kv > 1}, {1 < q_len < 128, n_kv 1}, {1 < q_len < 128, n_kv > 1},
  {q_len = 128, n_kv 1 (only without a sink)}, {q_len = 128, n_kv > 1}, {q_len > 128}: at most 7, 6 with sinks,
  4 without forced decoding.
* the overlay: none (analytic; padding as per-row intervals), holes in the padding (code ``real_key``), and for each
  structure of unrecognized transformers mask function (dynamo guards the nested functions, so packed sequences on
  sliding and on full layers are two structures) up to four: the function itself, with holes (``and_mask``), with
  offsets (``shifted``: a cached continuation), with offsets and holes. Without packing 2; packed sequences on both
  layer types add 2 x 4.

So a typical RL run (one policy plus a frozen reference, sinks, no packing, ``auto`` kernel) has at most
3 x 2 x 4 x 2 = 48 graphs; with packed batches (padding-free, uncached in practice: overlays analytic, holes, packed
x 2 layer types) 96; forced flex decoding adds at most 3 x 2 x 2 x 2 = 24 more; every combination at once would be
3 x 2 x 6 x 10 = 360. :data:`MAX_GRAPHS` = 128 covers the practical maximum with a
third to spare. The goal is "never dense", not "few graphs": a graph costs one compile (seconds to a minute for
flex forward + backward) and a guard check per call (microseconds), a dense fallback costs S x S memory; so the limit
is a backstop against an unbounded pattern (e.g. a per-call closure), well below dynamo's global
``accumulated_recompile_limit`` (256). Past it the run fails loudly (below), never dense.

Memory outside the kernel: with a sink, K and V get their zero row by ``F.pad`` (:func:`with_sink_slot`, just before
the region, which also makes the K/V layout one layout for cached and uncached calls), once per layer and call,
which copies the layer's whole K and V. For training and uncached prefill that is one extra copy of tensors of
size S. During a cached continuation (a new turn on a KV cache) it copies the *whole cache* of each layer per call:
memory and time linear in the cached length (transient, freed after the layer), not quadratic, but for a short turn
on a long cache it dominates the kernel's input traffic. Decoding (at most 16 queries, no grad) takes the blockwise
path and does not pad.

Never dense: called eagerly (recompile limit hit, ``torch.compiler.set_stance("force_eager")``, dynamo disabled),
flex would materialize S x S scores. The region raises :class:`FlexNotCompiledError` instead; it is compiled with
``fullgraph=True``, which in torch 2.13 turns "recompile limit reached" into a hard ``FailOnRecompileLimitHit``
(reported as the same error), and the ``torch.compiler.is_compiling()`` check catches every other eager route
without relying on torch's once-per-process warning. Uncompiled use on CPU (tests, ``no_grad`` only: PyTorch's CPU
flex has no backward) calls :func:`flex_sink_attention` directly.

Left out: score_mod biases other than the sink, per-head masks, kernel-option tuning.
"""

from __future__ import annotations

import functools
from collections import OrderedDict
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch.nn.attention.flex_attention import BlockMask, flex_attention

from . import blocks
from .masks import MaskMod, SinkFlexMask, and_masks, data_mask, padding_mask, real_key_spans

__all__ = [
    "COMPILE_BACKEND", "FLEX_BLOCK", "MAX_GRAPHS", "TABLES", "FlexInputs", "FlexNotCompiledError", "GraphKey",
    "TableCache", "block_mask", "check_lengths", "compiled", "compiled_graph_count", "flex_inputs",
    "flex_sink_attention", "graph_key", "inductor_split", "inputs_from_block_mask", "run_compiled", "with_sink_slot",
]

FLEX_BLOCK = 128  # FlexAttention's default sparse block size
NO_WINDOW = 1 << 30  # "window" of full layers: larger than any position
UNCONSTRAINED_Q_OFFSET = 1 << 29  # with NO_WINDOW: causal AND window hold everywhere (user BlockMasks)
MAX_GRAPHS = 128  # recompile limit of the compiled region: the known set above is at most 96 in practice
COMPILE_BACKEND = "inductor"  # tests count graphs with the same front end and a counting backend


class FlexNotCompiledError(RuntimeError):
    """FlexAttention would run uncompiled on CUDA, i.e. densely (S x S scores): refused."""


class FlexInputs(NamedTuple):
    """What the compiled region reads besides q/k/v: block tables, mask data, an optional extra mask_mod."""

    tables: tuple[torch.Tensor, ...]  # kv_num, kv_idx, full_kv_num, full_kv_idx, q_num, q_idx, full_q_num, full_q_idx
    params: torch.Tensor  # int32 [7]: q_offset, kv_offset, window, prefix, q_len, kv_len, sink index (-1: none)
    rows: torch.Tensor  # int32 [B, 2]: real (unpadded) keys of row b are local indices [start, end)
    extra: MaskMod | None  # AND-ed in, evaluated on clamped indices; None for analytic masks
    block: tuple[int, int]  # (q_block, kv_block) of the tables


class TableCache:
    """Block tables by mask shape, process-wide, least recently used out first: every layer, step and padded batch
    of one shape shares them. ``builds`` counts the tables built (not served from the cache)."""

    def __init__(self, size: int = 64):
        self.size, self.builds, self._tables = size, 0, OrderedDict()

    def get(self, mask: SinkFlexMask, device, sink: bool, block: int) -> tuple[torch.Tensor, ...]:
        demote = mask.padding is not None or mask.extra is not None
        key = (mask.q_len, mask.kv_len, mask.q_offset, mask.kv_offset, mask.window, mask.prefix, sink, demote, block,
               str(device))
        if key in self._tables:
            self._tables.move_to_end(key)
            return self._tables[key]
        partial, full = blocks.tile_kinds(mask, sink, demote, block)
        self._tables[key] = tables = tuple(t.to(device) for t in blocks.flex_tables(partial[None, None], full[None, None]))
        self.builds += 1
        if len(self._tables) > self.size:
            self._tables.popitem(last=False)
        return tables

    def values(self):
        return self._tables.values()

    def __len__(self) -> int:
        return len(self._tables)

    def clear(self) -> None:
        self._tables.clear()


TABLES = TableCache()


def flex_inputs(mask: SinkFlexMask, device, sink: bool, block: int = FLEX_BLOCK) -> FlexInputs:
    """Tables (process cache) and mask data (cached on the mask, so the layers of one forward share them)."""
    device = torch.device(device)
    key = ("flex_inputs", sink, block, str(device))
    if key not in mask.cache:
        rows, extra = None, mask.extra
        if mask.padding is not None:
            padding = mask.padding.to(device)
            rows = real_key_spans(padding)  # one host sync per mask (i.e. per forward and layer type)
            if rows is None:  # holes: not an interval, so the exact per-key tensor joins as an extra mask_mod
                hole_mod = padding_mask(padding)
                extra = hole_mod if extra is None else and_masks(extra, hole_mod)
        if rows is None:
            rows = torch.tensor([[0, mask.kv_len]], dtype=torch.int32).expand(mask.batch_size, 2)
        window = NO_WINDOW if mask.window is None else mask.window
        sink_at = mask.kv_len if sink else -1
        values = [mask.q_offset, mask.kv_offset, window, mask.prefix, mask.q_len, mask.kv_len, sink_at]
        params = torch.tensor(values, dtype=torch.int32)
        mask.cache[key] = FlexInputs(
            TABLES.get(mask, device, sink, block), params.to(device), rows.to(device, torch.int32).contiguous(), extra,
            (block, block),
        )
    return mask.cache[key]


def check_lengths(mask: SinkFlexMask | BlockMask, query: torch.Tensor, key: torch.Tensor) -> None:
    """The mask must describe exactly these q/k: the sink key goes at local index ``key.shape[2]`` while the mask
    data says ``kv_len``; were they to differ, the sink would silently take the place of a real key (or the mask
    would cover keys that are not there)."""
    q_len, kv_len = query.shape[2], key.shape[2]
    if isinstance(mask, BlockMask):
        got = tuple(mask.seq_lengths)
        if got != (q_len, kv_len):
            raise ValueError(
                f"sink_flex: the BlockMask's seq_lengths {got} must equal (q_len, kv_len) = ({q_len}, {kv_len}) of "
                "query and key (the sink key is placed after the last key)"
            )
    elif (mask.q_len, mask.kv_len) != (q_len, kv_len):
        raise ValueError(
            f"sink_flex: the mask has q_len {mask.q_len}, kv_len {mask.kv_len} but query has {q_len} and key {kv_len} "
            "positions (the sink key is placed after the last key, so they must match)"
        )


def inputs_from_block_mask(block_mask: BlockMask, batch_size: int, sink: bool) -> FlexInputs:
    """A user BlockMask: its tables (plus the sink slot), its ``(q_block, kv_block)`` sizes and its mask_mod as the
    extra; no causal structure added. Lengths: see :func:`check_lengths`."""
    q_len, kv_len = block_mask.seq_lengths
    visited, full = blocks.block_mask_structure(block_mask)
    q_block, kv_block = (int(size) for size in block_mask.BLOCK_SIZE)
    if sink:
        visited, full = blocks.with_sink_block(visited, full, kv_len, kv_block)
    device = block_mask.kv_num_blocks.device
    params = torch.tensor([UNCONSTRAINED_Q_OFFSET, 0, NO_WINDOW, 0, q_len, kv_len, kv_len if sink else -1],
                          dtype=torch.int32, device=device)
    rows = torch.tensor([[0, kv_len]], dtype=torch.int32, device=device).expand(batch_size, 2).contiguous()
    return FlexInputs(
        blocks.flex_tables(visited & ~full, full), params, rows, block_mask.mask_mod, (q_block, kv_block)
    )


# ----------------------------------------------------------------------------------------------------------------
# The kernel call


def _sink_score_mod(params: torch.Tensor, sinks: torch.Tensor) -> Callable:
    def sink_score(score, b, h, q_idx, kv_idx):
        return torch.where(kv_idx == params[6], sinks[h], score)

    return sink_score


def with_sink_slot(key: torch.Tensor, value: torch.Tensor, sinks: torch.Tensor | None):
    """K and V as the kernel reads them: with the zero-value sink key at local index kv_len (a copy of each), and
    contiguous either way, so that cached (concatenated) and uncached (transposed view) K/V are one layout, i.e. one
    graph, not two."""
    if sinks is None:
        return key.contiguous(), value.contiguous()
    return torch.nn.functional.pad(key, (0, 0, 0, 1)), torch.nn.functional.pad(value, (0, 0, 0, 1))


def flex_sink_attention(query, key, value, inputs: FlexInputs, scale: float, sinks: torch.Tensor | None,
                        slot_added: bool = False):
    """``[B, H, Sq, Dv]`` in the q/k/v dtype (one dtype; the caller casts). ``sinks`` [H] or None (no sink slot);
    ``slot_added``: key/value come from :func:`with_sink_slot` already."""
    score_mod = None
    if sinks is not None:  # the zero-value sink key at local index kv_len
        if not slot_added:
            key, value = with_sink_slot(key, value, sinks)
        # The sink logit in the dtype flex scores in: fp32 for bf16/fp16/fp32 inputs, fp64 for fp64 (an fp32 sink
        # there rounds the logit, ~1e-6 relative on its gradient: the fp64 checks' tolerance).
        score_mod = _sink_score_mod(inputs.params, sinks.to(torch.promote_types(query.dtype, torch.float32)))
    block_mask = BlockMask(
        (query.shape[2], key.shape[2]),
        *inputs.tables,
        BLOCK_SIZE=inputs.block,
        mask_mod=data_mask(inputs.params, inputs.rows, inputs.extra),
    )
    return flex_attention(
        query, key, value, score_mod=score_mod, block_mask=block_mask, scale=scale,
        enable_gqa=query.shape[1] != key.shape[1],
    )


def _compiled_region(query, key, value, inputs, scale, sinks):  # key/value from with_sink_slot
    if not torch.compiler.is_compiling():  # dynamo ran this frame eagerly: flex would be dense
        raise FlexNotCompiledError(
            "sink_flex: FlexAttention would run uncompiled on CUDA (dense S x S scores); refusing. Causes: "
            "torch.compiler.set_stance('force_eager'), TORCHDYNAMO_DISABLE, or a recompile limit; "
            f"see modeling_sinkmoe.sink_flex.flex_cuda (at most {MAX_GRAPHS} graphs are expected)"
        )
    return flex_sink_attention(query, key, value, inputs, scale, sinks, slot_added=True)


@functools.cache
def compiled(backend="inductor"):
    return torch.compile(_compiled_region, backend=backend, dynamic=True, fullgraph=True)


def run_compiled(query, key, value, inputs: FlexInputs, scale: float, sinks):
    """The compiled region with this module's recompile limit, duck sizing off, and a clear error past the limit."""
    if torch.compiler.is_compiling():  # inside a user's torch.compile(model): that compile covers flex
        return flex_sink_attention(query, key, value, inputs, scale, sinks)
    region = compiled(COMPILE_BACKEND)
    key, value = with_sink_slot(key, value, sinks)  # eager: the layout entering the region is always contiguous
    try:
        with (
            torch._dynamo.config.patch(recompile_limit=MAX_GRAPHS),
            torch.fx.experimental._config.patch(use_duck_shape=False),
        ):
            return region(query, key, value, inputs, scale, sinks)
    except torch._dynamo.exc.FailOnRecompileLimitHit as exc:
        raise FlexNotCompiledError(
            f"sink_flex: the compiled FlexAttention region exceeded {MAX_GRAPHS} graphs (a shape or mask pattern "
            "outside the known set of modeling_sinkmoe.sink_flex.flex_cuda); running on would be uncompiled, i.e. dense. "
            "TORCH_LOGS=recompiles shows which guard failed"
        ) from exc


class GraphKey(NamedTuple):
    """One compiled graph of the region: everything dynamo specializes on that varies within a model's run (see the
    module docstring). Two calls with equal keys share a graph; the emulated-compile test checks exactly that."""

    grad_mode: bool
    requires_grad: tuple[bool, bool, bool, bool]  # query, key, value, sinks
    batch_one: bool  # dynamo's 0/1 size specialization of the batch ...
    q_len_one: bool  # ... of the query length (a decode step on the forced flex kernel) ...
    n_q_one: bool  # ... and of the block tables' query and key block counts
    n_kv_one: bool
    overlay: object  # code of the extra mask_mod (None: analytic), which dynamo guards


def graph_key(query, key, value, inputs: FlexInputs, sinks) -> GraphKey:
    """The :class:`GraphKey` of a call of :func:`run_compiled` with these arguments."""
    grads = tuple(t is not None and t.requires_grad for t in (query, key, value, sinks))
    overlay = None if inputs.extra is None else getattr(inputs.extra, "__code__", type(inputs.extra))
    return GraphKey(torch.is_grad_enabled(), grads, query.shape[0] == 1, query.shape[2] == 1,
                    inputs.tables[0].shape[-1] == 1, inputs.tables[1].shape[-1] == 1, overlay)


def inductor_split(query) -> bool:
    """Inductor's own guard while lowering (flex-decoding below 128 queries, the flex kernel above), which splits a
    dynamo graph in two on CUDA; not visible to the emulated compile."""
    return query.shape[2] < 128


def compiled_graph_count() -> int:
    """Graphs dynamo holds for the compiled region (all backends), for reports and tests."""
    return len(torch._dynamo.eval_frame._debug_get_cache_entry_list(_compiled_region))


def block_mask(mask: SinkFlexMask, device, sink: bool = False, block: int = FLEX_BLOCK) -> BlockMask:
    """The BlockMask flex sees for ``mask`` (without the sink slot unless ``sink``), for callers outside the region."""
    inputs = flex_inputs(mask, device, sink, block)
    seq_lengths = (mask.q_len, mask.kv_len + int(sink))
    mask_mod = data_mask(inputs.params, inputs.rows, inputs.extra)
    return BlockMask(seq_lengths, *inputs.tables, BLOCK_SIZE=(block, block), mask_mod=mask_mod)
