"""The fused kernels of ``sink_flex``: PyTorch's SDPA for plain causal attention over each row's real tokens, and,
for sinks on CPU in fp32, its flash kernel plus the sink rescale from the kernel's own log-sum-exp.

Exact, and memory linear in S. Which calls may take them is the dispatcher's decision (:mod:`.attention`); masks
other than plain causal (sliding windows shorter than the row, a visible prefix, prefix trees) never reach here.
"""

from __future__ import annotations

import torch

__all__ = ["FlashSinksCPU", "fused_sinks_supported", "sdpa_causal"]


class FlashSinksCPU(torch.autograd.Function):
    """Causal attention with a zero-value sink on PyTorch's CPU flash kernel: ``O = sigmoid(lse - s) * O_flash``.

    The kernel returns the log-sum-exp it computed, so the sink costs one elementwise rescale. Backward: with
    ``w = sigmoid(lse - s)`` and ``F = w * O``, the flash backward run on ``grad_out = w * g`` and ``out = F`` gives the
    exact dq/dk/dv (its ``rowsum(grad_out * out)`` term then carries the sink's share of d lse as well), and
    ``ds = -sum(rowsum(g * F) * (1 - w))``. A private ATen op (PyTorch keeps it for its own SDPA dispatch): SDPA's
    public function returns no lse, and without it the sink would need a second pass over the keys.
    """

    @staticmethod
    def forward(ctx, query, key, value, sinks, scale):
        out, lse = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu(query, key, value, 0.0, True, scale=scale)
        w = torch.sigmoid(lse - sinks[:, None])
        final = out * w.unsqueeze(-1)
        ctx.save_for_backward(query, key, value, final, lse, w)
        ctx.scale = scale
        return final

    @staticmethod
    def backward(ctx, grad):
        query, key, value, final, lse, w = ctx.saved_tensors
        dq, dk, dv = torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward(
            grad * w.unsqueeze(-1), query, key, value, final, lse, 0.0, True, scale=ctx.scale)
        dsinks = -((grad * final).sum(-1) * (1 - w)).sum((0, 2))
        return dq, dk, dv, dsinks, None


def fused_sinks_supported(query, key, value, sinks) -> bool:
    """Sinks run on the CPU flash kernel in fp32 outside autocast (bf16 would round the output twice: once in the
    kernel, once after the rescale); elsewhere they take the blockwise or flex kernel."""
    return (query.device.type == "cpu" and not torch.is_autocast_enabled("cpu")
            and all(t.dtype == torch.float32 for t in (query, key, value, sinks)))


def sdpa_causal(query, key, value, rows, scale, sinks=None) -> torch.Tensor:
    """Plain causal: PyTorch's fused SDPA (flash on CPU and CUDA; memory linear in S), per row's real span; with
    sinks, the CPU flash kernel and its lse (:class:`FlashSinksCPU`).

    Exact, and the same kernel transformers' ``sdpa`` backend runs for unpadded batches; padded batches run one
    call per row over its real tokens instead of materializing a [B, 1, S, S] mask.
    """
    gqa = query.shape[1] != key.shape[1]

    def attend(q, k, v):
        if sinks is not None:
            return FlashSinksCPU.apply(q, k, v, sinks, scale)
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, is_causal=True, scale=scale, enable_gqa=gqa)

    if all(r == (0, key.shape[2]) for r in rows):
        return attend(query, key, value)
    out = query.new_zeros(*query.shape[:3], value.shape[-1])
    for b, (start, end) in enumerate(rows):
        if end > start:
            span = slice(start, end)
            out[b, :, span] = attend(query[b : b + 1, :, span], key[b : b + 1, :, span], value[b : b + 1, :, span])[0]
    return out
