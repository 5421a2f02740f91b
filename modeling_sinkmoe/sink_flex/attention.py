"""The ``sink_flex`` dispatcher: transformers' attention function and mask function, and the sink rescale.

Semantics are eager attention with a zero-value sink logit ``s_h`` per head: ``O = sigmoid(lse - s_h) * O_std`` with
``lse`` the fp32 log-sum-exp of the visible scores, mask = causal AND (sliding window OR key < p) AND padding (p is
``config.visible_prefix_length`` on sliding layers, 0 for models without it). Models without sinks (``s_aux=None``)
get plain attention. The dispatcher picks one kernel per call (:func:`select_kernel`):

* kernel choice ``auto``, plain causal over each row's contiguous real tokens, no sinks: PyTorch's fused SDPA
  (:mod:`.sdpa`), on any device;
* kernel choice ``auto``, CPU, fp32, any mask that is a few dense parts (:mod:`.blocks`): causal training rows,
  prefill after a cache, decode (a single query also under a sliding window and prefix), a sliding window's band
  without a visible prefix (chunks of queries over their windows' keys), the packer's prefix-tree rows (under a
  window without a visible prefix, as bands too): PyTorch's CPU flash kernel once per part, merged by its lse, which
  also gives the sink rescale (:mod:`.sdpa`), with or without sinks;
* kernel choice ``auto``, CPU, fp32, a batched decode step inside :func:`.shared.shared_prefix` on a layer without a
  window: the CPU flash kernel reading each group's shared keys once for all its rows (:mod:`.sdpa`);
* ``flex``: compiled FlexAttention (:mod:`.flex_cuda`), the default on CUDA; never run uncompiled there;
* ``blockwise``: exact row-block / key-chunk attention in plain PyTorch (:mod:`.blockwise`), on CPU what the flash
  kernel does not take (a band with a visible prefix, in rows or trees, unrecognized mask functions, bf16,
  batched decode of full layers outside a shared-prefix layout), the decode path (few queries, no grad) on CUDA;
  also what a dense 4D tensor mask runs on.

Override with the env var ``SINK_FLEX_KERNEL=flex|blockwise|auto`` (wins) or a config attribute ``sink_flex_kernel``.

Left out (each raises): attention dropout, bidirectional attention, logit softcapping and position biases; mask
overlays that unmask keys outside causal AND (window OR prefix) are not supported (see :mod:`.masks`).
"""

from __future__ import annotations

import os

import torch
from torch.nn.attention.flex_attention import BlockMask
from transformers import AttentionInterface, AttentionMaskInterface
from transformers.masking_utils import bidirectional_mask_function, causal_mask_function, prepare_padding_mask

from . import flex_cuda
from .blocks import PrefixTreeBlockMask, batched_decode_parts, mask_parts
from .blockwise import blockwise_attention
from .masks import (
    SinkFlexMask,
    all_true,
    is_standard_mask_function,
    left_padded_prefix_start,
    offset_mask,
    visible_prefix_length,
)
from .sdpa import flash_parts, flash_parts_supported, flash_shared_prefix, sdpa_causal
from .shared import SharedPrefix, current_shared_prefix

__all__ = ["KERNELS", "KERNEL_ENV", "common_dtype", "compiles_flex", "select_kernel", "sink_flex_attention_forward", "sink_flex_mask", "sink_rescale",
           "to_mask"]

KERNEL_ENV = "SINK_FLEX_KERNEL"
KERNELS = ("auto", "flex", "blockwise")
SUPPORTED_DEVICES = ("cpu", "cuda")
DECODE_MAX_QUERIES = 16  # at most this many queries and no grad: the blockwise path beats compiling flex per length


def sink_rescale(out: torch.Tensor, lse: torch.Tensor, sinks: torch.Tensor | None) -> torch.Tensor:
    """``out [B, H, S, D] * sigmoid(lse - s_h)`` in fp32: the sink's share of the softmax mass is removed exactly.

    sigmoid(lse - s) = exp(lse) / (exp(lse) + exp(s)); a row with nothing visible has lse = -inf and gives 0.
    Used after the blockwise kernel, whose ``out`` is fp32, so the caller's cast is the only rounding. (The flex
    kernel takes the sink as an extra key instead, see :mod:`.flex_cuda`.)
    """
    if sinks is None:
        return out
    return out.float() * torch.sigmoid(lse - sinks.float()[:, None]).unsqueeze(-1)


def common_dtype(query, key, value) -> torch.dtype:
    """The one dtype q/k/v reach flex in: autocast's dtype when autocast is on (what eager's matmuls would use; RoPE
    leaves q/k fp32 while v comes out of an autocast linear in bf16), else the widest of the three."""
    device = query.device.type
    if torch.is_autocast_enabled(device):
        return torch.get_autocast_dtype(device)
    return torch.promote_types(torch.promote_types(query.dtype, key.dtype), value.dtype)


def compiles_flex(device: torch.device) -> bool:
    """Compiled FlexAttention is the CUDA kernel; on CPU flex runs uncompiled (a no_grad check of the same code)."""
    return device.type == "cuda"


def _flex(query, key, value, mask, scale, sinks):
    flex_cuda.check_lengths(mask, query, key)  # the sink key goes after the last key: the mask must end there
    dtype = common_dtype(query, key, value)
    query, key, value = (t.to(dtype) for t in (query, key, value))
    with_sink = sinks is not None
    if isinstance(mask, BlockMask):
        inputs = flex_cuda.inputs_from_block_mask(mask, query.shape[0], with_sink)
    else:
        inputs = flex_cuda.flex_inputs(mask, query.device, with_sink)
    if compiles_flex(query.device):
        with torch.autocast(query.device.type, enabled=False):  # q/k/v already share a dtype; the kernel is fp32
            return flex_cuda.run_compiled(query, key, value, inputs, scale, sinks)
    # uncompiled CPU flex, only without grad: PyTorch refuses inputs that require grad there
    detached = (t.detach() for t in (query, key, value))
    return flex_cuda.flex_sink_attention(*detached, inputs, scale, None if sinks is None else sinks.detach())


def _kernel_choice(module: torch.nn.Module) -> str:
    return os.environ.get(KERNEL_ENV) or getattr(getattr(module, "config", None), "sink_flex_kernel", None) or "auto"


def select_kernel(choice: str, query: torch.Tensor, needs_grad: bool) -> str:
    """``flex`` or ``blockwise`` for a call (the fused SDPA path is taken before, where the mask allows it):
    ``auto`` is flex on CUDA except for decoding, blockwise on CPU; a forced choice runs as forced."""
    device = query.device.type
    if device not in SUPPORTED_DEVICES:
        raise ValueError(f"sink_flex: unsupported device {query.device} (supported: {', '.join(SUPPORTED_DEVICES)})")
    if choice not in KERNELS:
        raise ValueError(
            f"sink_flex: unknown kernel {choice!r} from {KERNEL_ENV} / config.sink_flex_kernel, use {KERNELS}"
        )
    if choice == "auto":
        decoding = query.shape[2] <= DECODE_MAX_QUERIES and not needs_grad
        return "flex" if device == "cuda" and not decoding else "blockwise"
    if choice == "flex" and not compiles_flex(query.device) and needs_grad:
        raise ValueError(
            "sink_flex: the flex kernel has no backward on CPU (PyTorch refuses it); "
            f"use {KERNEL_ENV}=blockwise (the CPU default) or run under torch.no_grad()"
        )
    return choice


def to_mask(attention_mask, module, query, key, sliding_window=None) -> SinkFlexMask | BlockMask | torch.Tensor:
    """What the kernels take for an attention function's ``attention_mask``: a SinkFlexMask or BlockMask as given,
    a dense tensor cut to the keys, and for None causal attention with the queries aligned to the end of the keys."""
    if isinstance(attention_mask, (SinkFlexMask, BlockMask)):
        return attention_mask
    if isinstance(attention_mask, torch.Tensor):
        return attention_mask[:, :, :, : key.shape[-2]]
    if attention_mask is None:  # called without a mask: causal, queries aligned to the end of the keys
        q_len, kv_len = query.shape[2], key.shape[2]
        prefix = visible_prefix_length(getattr(module, "config", None)) if sliding_window is not None else 0
        return SinkFlexMask(query.shape[0], q_len, kv_len, kv_len - q_len, 0, sliding_window, prefix, None, None)
    raise TypeError(
        "sink_flex: attention_mask must be a SinkFlexMask (built by the registered mask function), a BlockMask, "
        f"a 4D tensor or None, got {type(attention_mask).__name__}"
    )


def _dense_parts(mask, query, key):
    """The mask as dense parts (:mod:`.blocks`) when it is one, for these queries and keys, else None."""
    if isinstance(mask, PrefixTreeBlockMask):
        lengths_match = tuple(mask.seq_lengths) == (query.shape[2], key.shape[2]) == (key.shape[2],) * 2
        return mask.parts if lengths_match and query.shape[0] == 1 else None
    if query.shape[0] > 1 and query.shape[2] <= DECODE_MAX_QUERIES:
        # batched decode: one blockwise matmul over the stacked rows beat a flash call per row (rollout benchmark,
        # 12.3-13.0 s against 13.3-13.6 s) and the one-call flash at 4K-8K cached keys (attention_speed --batch 8);
        # one flash call serves them all only when every row sees the same keys (a sliding layer's last window)
        if isinstance(mask, SinkFlexMask) and (mask.q_len, mask.kv_len) == (query.shape[2], key.shape[2]):
            return batched_decode_parts(mask, query.shape[0])
        return None
    if isinstance(mask, SinkFlexMask) and (mask.q_len, mask.kv_len) == (query.shape[2], key.shape[2]):
        return mask_parts(mask)
    return None


def _reads_shared_prefix(mask, query, key, layout: SharedPrefix) -> bool:
    """A decode step of the layout's rows on a layer where each query sees its row's whole shared span."""
    if query.shape[0] != layout.batch_size:
        raise ValueError(f"sink_flex: a shared_prefix layout of {layout.batch_size} rows is active, but attention "
                         f"was called on {query.shape[0]} rows")
    return (isinstance(mask, SinkFlexMask) and mask.window is None and mask.extra is None
            and query.shape[2] <= DECODE_MAX_QUERIES and (mask.q_len, mask.kv_len) == (query.shape[2], key.shape[2]))


def _plain_causal(parts, query) -> bool:
    """Each part is a row's real tokens, causally (training and prefill from the start): what SDPA's ``is_causal``
    computes, without a decode step's few queries."""
    # not when no row has a real token: SDPA would run nothing and the zeros would have no autograd node
    return query.shape[2] > DECODE_MAX_QUERIES and bool(parts) and all(
        len(spans) == 1 and spans[0] == (q0, q1, True) for _, q0, q1, spans in parts)


def _fused(query, key, value, mask, scale: float, sinks, needs_grad: bool) -> torch.Tensor | None:
    """``[B, H, S, D]`` from a fused kernel (:mod:`.sdpa`) when the call can take one, else None."""
    # a single row shares nothing with another: it skips the layout (and its batch check)
    layout = None if needs_grad or query.shape[0] == 1 else current_shared_prefix()
    fp32_cpu = flash_parts_supported(query, key, value, sinks)
    if layout is not None and _reads_shared_prefix(mask, query, key, layout) and fp32_cpu:
        return flash_shared_prefix(query, key, value, mask, layout, scale, sinks)
    parts = _dense_parts(mask, query, key)
    if parts is None:
        return None
    if sinks is None and _plain_causal(parts, query):
        return sdpa_causal(query, key, value, parts, scale)
    return flash_parts(query, key, value, parts, scale, sinks) if fp32_cpu else None


def sink_flex_attention_forward(
    module: torch.nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: SinkFlexMask | BlockMask | torch.Tensor | None,
    scaling: float | None = None,
    dropout: float = 0.0,
    sliding_window: int | None = None,
    s_aux: torch.Tensor | None = None,
    **kwargs,
) -> tuple[torch.Tensor, None]:
    """transformers attention function. query [B, H, Sq, D], key/value [B, Hkv, Skv, D] -> ([B, Sq, H, Dv], None)."""
    # A decode step's kernel takes ~150 us at 1K keys: each microsecond spent here shows in its ratio to SDPA, so
    # the checks read each shape once and the kernel choice is only validated where no fused kernel ran.
    if dropout > 0:
        raise ValueError(f"sink_flex: attention dropout is not supported (got dropout={dropout}); set it to 0")
    if kwargs:
        for unsupported in ("softcap", "position_bias"):
            if kwargs.get(unsupported) is not None:
                raise ValueError(f"sink_flex: {unsupported} is not supported")
    q_shape, k_shape, v_shape = query.shape, key.shape, value.shape
    if q_shape[-1] != k_shape[-1]:
        raise ValueError(f"sink_flex: head_dim mismatch, query has {q_shape[-1]} and key has {k_shape[-1]}")
    if q_shape[1] % k_shape[1] or k_shape[1] != v_shape[1] or k_shape[2] != v_shape[2]:
        raise ValueError(
            f"sink_flex: incompatible shapes query {tuple(q_shape)}, key {tuple(k_shape)}, value {tuple(v_shape)}")
    if s_aux is not None and s_aux.shape != (q_shape[1],):
        raise ValueError(f"sink_flex: s_aux must have one sink logit per query head, got shape {tuple(s_aux.shape)}")
    scale = q_shape[-1] ** -0.5 if scaling is None else scaling
    mask = to_mask(attention_mask, module, query, key, sliding_window)
    needs_grad = torch.is_grad_enabled() and (query.requires_grad or key.requires_grad or value.requires_grad or (
        s_aux is not None and s_aux.requires_grad))
    choice = _kernel_choice(module)
    # a forced kernel runs as forced; on another device select_kernel raises below
    if choice == "auto" and (query.is_cpu or query.is_cuda):
        out = _fused(query, key, value, mask, scale, s_aux, needs_grad)
        if out is not None:
            return out.transpose(1, 2).contiguous(), None
    kernel = select_kernel(choice, query, needs_grad)
    if kernel == "flex" and not isinstance(mask, torch.Tensor):
        out = _flex(query, key, value, mask, scale, s_aux)
    else:
        out, lse = blockwise_attention(query, key, value, mask, scale)
        out = sink_rescale(out, lse, s_aux).to(query.dtype)
    return out.transpose(1, 2).contiguous(), None


def sink_flex_mask(
    batch_size: int,
    q_length: int,
    kv_length: int,
    q_offset: int | torch.Tensor = 0,
    kv_offset: int = 0,
    mask_function=causal_mask_function,
    attention_mask: torch.Tensor | None = None,
    local_size: int | None = None,
    config=None,
    **kwargs,
) -> SinkFlexMask:
    """transformers mask function: a :class:`SinkFlexMask` instead of a [B, 1, q, kv] tensor.

    The window (``local_size``, set by transformers on sliding layers) and the visible prefix (:func:`.masks.
    visible_prefix_length` of ``config``) arrive as data. When ``mask_function`` is exactly the standard one for them
    (:func:`.masks.is_standard_mask_function`) the mask is analytic; otherwise it is kept (with offsets) and
    evaluated exactly on every visited tile.
    """
    if not getattr(config, "is_causal", True) or mask_function is bidirectional_mask_function:
        raise ValueError("sink_flex: only causal attention is supported (got a bidirectional mask request)")
    q_offset, kv_offset = int(q_offset), int(kv_offset)
    window = local_size  # transformers passes the window of sliding layers
    prefix = visible_prefix_length(config) if window is not None else 0
    extra = None
    if not is_standard_mask_function(mask_function, sliding=window is not None, prefix=prefix):
        # the exact function goes along; window/prefix only bound which tiles are visited
        if (start := left_padded_prefix_start(mask_function, window is not None, prefix)) is not None:
            # each row's prefix begins at its first real key: window OR the first (latest start + p) keys bound them
            prefix += start
        elif prefix:
            # an unrecognized overlay may place the prefix elsewhere (packed sequences restart positions per document,
            # so each document has its own prefix): only causality still bounds the tiles
            window, prefix = None, 0
        extra = offset_mask(mask_function, q_offset, kv_offset)
    padding = None
    if attention_mask is not None:
        padding = prepare_padding_mask(attention_mask, kv_length, kv_offset)[:, kv_offset : kv_offset + kv_length]
        padding = padding.to(torch.bool)
        padding = None if all_true(padding) else padding
    return SinkFlexMask(batch_size, q_length, kv_length, q_offset, kv_offset, window, prefix, padding, extra)


AttentionInterface.register("sink_flex", sink_flex_attention_forward)
AttentionMaskInterface.register("sink_flex", sink_flex_mask)
