"""``sink_flex``: an attention backend for any transformers model, with exact learned attention sinks and no S x S
memory. Importing it registers ``attn_implementation="sink_flex"`` (attention function and mask function).

Layers, each importing only the ones below it: :mod:`.attention` (the dispatcher: transformers' signatures, kernel
choice, the sink rescale) -> the kernels :mod:`.sdpa` (fused SDPA / CPU flash), :mod:`.blockwise` (CPU and decode)
and :mod:`.flex_cuda` (the compiled FlexAttention region) -> :mod:`.checkpointing` (results kept across activation
checkpointing's recompute), :mod:`.shared` (which rows of a batched decode share their first keys) and
:mod:`.blocks` (block structure and the tables it is emitted as) -> :mod:`.masks` (every mask_mod, and
:class:`SinkFlexMask`).

The names below are the public surface; the modules' own ``__all__`` list what a kernel-level caller may use.
"""

from .attention import (
    KERNEL_ENV,
    KERNELS,
    select_kernel,
    sink_flex_attention_forward,
    sink_flex_mask,
    sink_rescale,
    to_mask,
)
from .blocks import prefix_tree_block_mask
from .blockwise import blockwise_attention
from .checkpointing import keep_attention
from .flex_cuda import FlexNotCompiledError
from .masks import SinkFlexMask, VisiblePrefix, real_spans, visible_prefix_length
from .shared import SharedPrefix, shared_prefix

__all__ = [
    "KERNELS",
    "KERNEL_ENV",
    "FlexNotCompiledError",
    "SharedPrefix",
    "SinkFlexMask",
    "VisiblePrefix",
    "blockwise_attention",
    "keep_attention",
    "prefix_tree_block_mask",
    "real_spans",
    "select_kernel",
    "shared_prefix",
    "sink_flex_attention_forward",
    "sink_flex_mask",
    "sink_rescale",
    "to_mask",
    "visible_prefix_length",
]
