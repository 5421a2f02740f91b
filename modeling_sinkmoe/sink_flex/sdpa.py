"""The fused kernels of ``sink_flex``: PyTorch's SDPA for plain causal attention over each row's real tokens, and
PyTorch's CPU flash kernel for attention given as dense parts (:mod:`.blocks`: causal training rows, prefill after a
cache, decode, a sliding window's band, prefix trees) and for batched decode over shared prompts (:mod:`.shared`),
merged and sink-rescaled from the kernel's own log-sum-exp.

Exact, and memory linear in S. Which calls may take them is the dispatcher's decision (:mod:`.attention`); masks
that are not dense parts (a band with a visible prefix, in rows or prefix trees) never reach here.
"""

from __future__ import annotations

import functools

import torch

from .blocks import EVERY_ROW, Band, Parts
from .checkpointing import kept_or_computed
from .masks import SinkFlexMask
from .shared import SharedPrefix

__all__ = ["FlashPartsCPU", "flash_parts", "flash_parts_supported", "flash_shared_prefix", "sdpa_causal"]

# the overloads themselves: a packet's Python __call__ costs more than a decode step's rescale
_flash = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu.default
_flash_backward = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward.default


class FlashPartsCPU(torch.autograd.Function):
    """Attention as a union of dense parts on PyTorch's CPU flash kernel, with an optional zero-value sink.

    Each query segment attends each of its key spans in one kernel call; the calls' outputs merge by their
    log-sum-exps (``O = sum_i exp(lse_i - L) O_i``, ``L = logsumexp_i lse_i``), which is exact, and the sink costs one
    rescale: ``F = w * O`` with ``w = sigmoid(L - s)``. Queries in no segment get zeros.

    Backward: the flash backward of each part, run with the union's ``out = F``, ``lse = L`` and ``grad_out = w * g``,
    recomputes the union's probabilities on that part's keys, and its ``rowsum(grad_out * out)`` term carries the
    sink's share of d L, so the parts' dq/dk/dv sum to the exact gradients; ``ds = -sum(rowsum(g * F) * (1 - w))``.
    A private ATen op (PyTorch keeps it for its own SDPA dispatch): SDPA's public function returns no lse, and
    without it neither the merge nor the sink is possible in one pass over the keys.
    """

    @staticmethod
    def forward(ctx, query, key, value, sinks, scale, parts: Parts):
        final, lse, w = kept_or_computed(lambda: _parts_forward(query, key, value, sinks, scale, parts))
        ctx.save_for_backward(query, key, value, final, lse, w)
        ctx.scale, ctx.parts = scale, parts
        return final

    @staticmethod
    def backward(ctx, grad):
        query, key, value, final, lse, w = ctx.saved_tensors
        grad_out = grad if w is None else grad * w.unsqueeze(-1)
        dq, dk, dv = torch.zeros_like(query), torch.zeros_like(key), torch.zeros_like(value)
        for rows, q0, q1, spans in ctx.parts:
            queries = (rows, slice(None), slice(q0, q1))
            for k0, k1, causal in spans:
                keys = (rows, slice(None), slice(k0, k1))
                dq_part, dk_part, dv_part = _flash_backward(
                    grad_out[queries], query[queries], key[keys], value[keys], final[queries], lse[queries], 0.0,
                    **_kind(causal, q1 - q0, k1 - k0, query), scale=ctx.scale)
                dq[queries] += dq_part
                dk[keys] += dk_part
                dv[keys] += dv_part
        dsinks = None if w is None else -((grad * final).sum(-1) * (1 - w)).sum((0, 2))
        return dq, dk, dv, dsinks, None, None


def _keys(key, value, rows: slice, k0: int, k1: int):
    if k0 == 0 and rows == EVERY_ROW and k1 == key.shape[2]:  # indexing costs more than a decode step's kernel
        return key, value
    return key[rows, :, k0:k1], value[rows, :, k0:k1]


def _kind(causal, queries: int, keys: int, like: torch.Tensor) -> dict:
    """A span's ``is_causal`` (and, for a :class:`.blocks.Band`, its ``attn_mask``) as the flash backward takes them."""
    if isinstance(causal, Band):
        return {"is_causal": False,
                "attn_mask": _band(queries, keys, causal.offset, causal.window, like.dtype, like.device)[0]}
    return {"is_causal": causal}


@functools.lru_cache(maxsize=64)  # a row's band parts share a few shapes (a tree's: one per ancestor gap)
def _band(queries: int, keys: int, offset: int, window: int, dtype, device) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A band span's ``[1, 1, queries, keys]`` additive mask (0 where ``offset - window < j - i <= offset``) and its
    queries that see none of these keys (None if every query sees some): the kernel gives those lse 0, not -inf."""
    diagonal = torch.arange(keys, device=device)[None, :] - torch.arange(queries, device=device)[:, None]
    visible = (diagonal <= offset) & (diagonal > offset - window)
    bias = torch.zeros(1, 1, queries, keys, dtype=dtype, device=device).masked_fill_(~visible, float("-inf"))
    blind = ~visible.any(-1)
    return bias, blind if bool(blind.any()) else None


def _piece(query, key, value, rows: slice, k0: int, k1: int, causal, scale: float):
    """One span's kernel call: ``(out, lse)`` of these queries over keys ``[k0, k1)``."""
    keys, values = _keys(key, value, rows, k0, k1)
    if not isinstance(causal, Band):
        return _flash(query, keys, values, 0.0, causal, scale=scale)
    bias, blind = _band(query.shape[2], k1 - k0, causal.offset, causal.window, query.dtype, query.device)
    out, lse = _flash(query, keys, values, 0.0, False, attn_mask=bias, scale=scale)
    # a blind query's output is 0 but its lse 0: the merge must weigh it 0
    return out, lse if blind is None else lse.masked_fill(blind, float("-inf"))


def _attend(query, key, value, rows: slice, q0: int, q1: int, spans, scale: float):
    """One query segment over its key spans: ``(out, lse)``, the spans' kernel calls merged by lse."""
    if q0 or rows != EVERY_ROW or q1 != query.shape[2]:
        query = query[rows, :, q0:q1]
    if len(spans) == 1:
        return _piece(query, key, value, rows, *spans[0], scale)
    pieces = [_piece(query, key, value, rows, k0, k1, causal, scale) for k0, k1, causal in spans]
    lses = torch.stack([piece[1] for piece in pieces])
    total = torch.logsumexp(lses, 0)
    weights = (lses - total).exp_().unsqueeze(-1)
    return sum(w * piece[0] for w, piece in zip(weights, pieces, strict=True)), total


def _one_segment(parts: Parts, query) -> bool:
    """Every query of every row in one segment: its result is the output itself, no scatter into zeros."""
    if len(parts) != 1:
        return False
    rows, q0, q1, _ = parts[0]
    return q0 == 0 and rows == EVERY_ROW and q1 == query.shape[2]


def _parts_forward(query, key, value, sinks, scale: float, parts: Parts):
    """``(final, lse, w)``: the merged parts, sink-rescaled by ``w`` (None without sinks)."""
    if _one_segment(parts, query):
        out, lse = _attend(query, key, value, *parts[0], scale)
    else:
        out = query.new_zeros(*query.shape[:3], value.shape[-1])
        lse = query.new_full(query.shape[:3], float("-inf"))
        for rows, q0, q1, spans in parts:
            out[rows, :, q0:q1], lse[rows, :, q0:q1] = _attend(query, key, value, rows, q0, q1, spans, scale)
    if sinks is None:
        return out, lse, None
    w = (lse - sinks.unsqueeze(-1)).sigmoid_()
    return out.mul_(w.unsqueeze(-1)), lse, w  # out is this function's own (a kernel's or a merge's result)


def flash_parts_supported(query, key, value, sinks) -> bool:
    """The CPU flash kernel takes parts and sinks in fp32 outside autocast (bf16 would round each part's output and
    then the merge and the rescale); elsewhere they take the blockwise or flex kernel."""
    fp32 = torch.float32  # written out: this runs on every decode call, where a generator costs microseconds
    return (query.is_cpu and query.dtype == fp32 and key.dtype == fp32 and value.dtype == fp32
            and (sinks is None or sinks.dtype == fp32) and not torch.is_autocast_enabled("cpu"))


def flash_parts(query, key, value, parts: Parts, scale: float, sinks=None) -> torch.Tensor:
    """Attention given as dense parts (:mod:`.blocks`: a mask's or a prefix tree's) on the CPU flash kernel, with
    an optional sink: :class:`FlashPartsCPU`."""
    if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in (query, key, value, sinks)):
        return FlashPartsCPU.apply(query, key, value, sinks, scale, parts)
    return _parts_forward(query, key, value, sinks, scale, parts)[0]  # decode and logprob passes: no autograd node


def flash_shared_prefix(query, key, value, mask: SinkFlexMask, layout: SharedPrefix, scale: float,
                        sinks=None) -> torch.Tensor:
    """Batched decode on the CPU flash kernel, reading each group's shared keys (:class:`.shared.SharedPrefix`) once.

    Every row attends its own keys (those from ``own_start`` on, as ``mask`` allows) in a call with an additive mask
    over the span they cover (one call for the rows in groups, one for the others, so that a row in no group does
    not widen everyone's span); each group's queries, stacked as the queries of one row, attend the group's shared
    span in one more call, which reads those keys once instead of once per row. The two merge by their lse, and the
    sink is the usual rescale. Exact for a mask under which every query sees its row's whole shared span (no window
    there), and for decoding only (no autograd node).
    """
    layout.check_real(mask.padding)
    rows_total, heads, q_len, dim = query.shape
    out = query.new_empty(rows_total, heads, q_len, value.shape[-1])
    lse = query.new_empty(rows_total, heads, q_len)
    for rows, first, bias, blind in _own_key_biases(mask, layout, query.device):
        own, own_lse = _flash(_take(query, rows), _take(key[:, :, first:], rows), _take(value[:, :, first:], rows),
                              0.0, False, attn_mask=bias, scale=scale)
        if blind is not None:  # the kernel gives a query that sees none of these keys lse 0: the merge must weigh it 0
            own, own_lse = own.masked_fill(blind[..., None], 0.0), own_lse.masked_fill(blind, float("-inf"))
        if rows is None:
            out, lse = own, own_lse
        else:
            out[rows], lse[rows] = own, own_lse
    for rows, (members, source, k0, k1) in zip(layout.group_rows, layout.groups, strict=True):
        n = members.shape[0]
        stacked = query[rows].transpose(0, 1).reshape(1, heads, n * q_len, dim)  # the group's queries as one row
        shared, shared_lse = _flash(stacked, key[source : source + 1, :, k0:k1], value[source : source + 1, :, k0:k1],
                                    0.0, False, scale=scale)
        shared = shared.reshape(heads, n, q_len, -1).transpose(0, 1)
        shared_lse = shared_lse.reshape(heads, n, q_len).transpose(0, 1)
        own_lse = lse[rows]
        total = torch.logaddexp(own_lse, shared_lse)
        out[rows] = (own_lse - total).exp_().unsqueeze(-1) * out[rows] + (shared_lse - total).exp_().unsqueeze(
            -1) * shared
        lse[rows] = total
    if sinks is None:
        return out
    return out.mul_((lse - sinks.unsqueeze(-1)).sigmoid_().unsqueeze(-1))


def _own_key_biases(mask: SinkFlexMask, layout: SharedPrefix, device) -> list:
    """Per bucket of rows (:attr:`.shared.SharedPrefix.own_key_buckets`): ``(rows, first key, additive mask, blind)``
    of the call over their own keys, ``blind`` the ``[rows, 1, q_len]`` queries that see none of them (None if
    none). Built once per mask and layout: a model's full layers share both."""
    cached = mask.cache.get("shared_prefix")
    if cached is not None and cached[0] is layout:
        return cached[1]
    # The mask is analytic and has no window here (:func:`.attention._reads_shared_prefix`): causal AND padding,
    # read directly (evaluating its mask_mod over the keys took most of a decode step's mask time).
    positions = torch.arange(mask.q_offset, mask.q_offset + mask.q_len, device=device)[:, None]
    biases = []
    for rows in layout.own_key_buckets:
        own_start = layout.own_start if rows is None else layout.own_start[rows]
        first = int(own_start.min())
        keys = torch.arange(first, mask.kv_len, device=device)
        visible = (keys + mask.kv_offset <= positions) & (keys >= own_start.to(device)[:, None, None])
        if mask.padding is not None:
            visible &= _take(mask.padding[:, None, first:], rows)
        bias = torch.zeros(visible.shape[0], 1, mask.q_len, keys.shape[0], device=device)
        blind = ~visible.any(-1)[:, None]
        biases.append((rows, first, bias.masked_fill_(~visible[:, None], float("-inf")),
                       blind if bool(blind.any()) else None))
    mask.cache["shared_prefix"] = layout, biases
    return biases


def _take(t: torch.Tensor, rows: torch.Tensor | None) -> torch.Tensor:
    return t if rows is None else t[rows]


def sdpa_causal(query, key, value, parts: Parts, scale: float) -> torch.Tensor:
    """Plain causal without sinks: PyTorch's fused SDPA (flash on CPU and CUDA; memory linear in S) over each row's
    real tokens, ``parts`` as :func:`.blocks.mask_parts` gives them (one causal span per row).

    Exact, and the same kernel transformers' ``sdpa`` backend runs for unpadded batches; padded batches run one
    call per row over its real tokens instead of materializing a [B, 1, S, S] mask.
    """
    gqa = query.shape[1] != key.shape[1]

    def attend(q, k, v):
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, is_causal=True, scale=scale, enable_gqa=gqa)

    if _one_segment(parts, query):
        return attend(query, key, value)
    out = query.new_zeros(*query.shape[:3], value.shape[-1])
    for rows, q0, q1, _ in parts:
        out[rows, :, q0:q1] = attend(query[rows, :, q0:q1], key[rows, :, q0:q1], value[rows, :, q0:q1])
    return out
