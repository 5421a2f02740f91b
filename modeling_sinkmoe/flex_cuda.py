"""FlexAttention kernel of ``sink_flex``: analytic BlockMasks (cached) and the flex call that returns the fp32 LSE.

The BlockMask is built from :func:`modeling_sinkmoe.masks.block_structure` (per-tile arithmetic on window, prefix
and offsets), never by evaluating the mask on S x S positions. It has B = H = 1 (broadcast) unless key padding makes
the tile pattern differ per sequence; then B is the batch and tiles holding padded keys become partial, tiles that are
all padding disappear. Fully visible tiles skip the mask_mod only when the mask is analytic (recognized transformers
pattern); otherwise every visited tile evaluates the exact mask_mod. Broadcast masks are cached process-wide by their
analytic key (lengths, offsets, window, prefix, device), so every layer and every training step of the same shape
reuses one; padded or unrecognized ones are cached on the mask object, i.e. shared by the layers of one forward.

Compilation happens in :mod:`modeling_sinkmoe.sink_flex` (together with the sink rescale); called uncompiled, these
functions run on CPU too, which the tests use under ``no_grad`` (PyTorch's CPU flex path is dense and has no backward).
Left out: score_mod biases, per-head masks, kernel-option tuning.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch.nn.attention.flex_attention import AuxRequest, BlockMask, flex_attention

from .masks import SinkFlexMask

FLEX_BLOCK = 128  # FlexAttention's default sparse block size
_CACHE: OrderedDict[tuple, BlockMask] = OrderedDict()
_CACHE_SIZE = 32


def _ordered(dense: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Block-level dense [B, H, nq, nk] bool -> (num_blocks [B, H, nq], indices [B, H, nq, nk]), visible first."""
    num = dense.sum(-1, dtype=torch.int32)
    idx = torch.argsort((~dense).to(torch.int32), dim=-1, stable=True).to(torch.int32)
    return num, idx


def build_block_mask(mask: SinkFlexMask, device: torch.device | str, block: int = FLEX_BLOCK) -> BlockMask:
    any_vis, all_vis = mask.block_structure(block, block)
    any_vis, all_vis = any_vis.to(device)[None], all_vis.to(device)[None]  # [1, nq, nk]
    if mask.kv_len % block:  # ragged last key block: let the mask_mod (and the kernel's bounds) handle it
        all_vis[..., -1] = False
    if mask.padding is not None:
        n_kv = any_vis.shape[-1]
        real = torch.nn.functional.pad(mask.padding.to(device), (0, n_kv * block - mask.kv_len))
        real = real.view(-1, n_kv, block)
        any_vis = any_vis & real.any(-1)[:, None, :]
        all_vis = all_vis & real.all(-1)[:, None, :]
    if mask.extra is not None:
        all_vis = torch.zeros_like(all_vis)
    partial = any_vis & ~all_vis
    num, idx = _ordered(partial[:, None])
    full_num, full_idx = _ordered(all_vis[:, None])
    return BlockMask.from_kv_blocks(
        num,
        idx,
        full_num,
        full_idx,
        BLOCK_SIZE=block,
        mask_mod=mask.mask_mod_for(block),
        seq_lengths=(mask.q_len, mask.kv_len),
    )


def block_mask_for(mask: SinkFlexMask, device: torch.device | str, block: int = FLEX_BLOCK) -> BlockMask:
    """The BlockMask for ``mask``, cached across layers (always) and across steps (when it broadcasts over batch)."""
    device = torch.device(device)
    key = (mask.q_len, mask.kv_len, mask.q_offset, mask.kv_offset, mask.window, mask.prefix, block, str(device))
    if mask.padding is None and mask.extra is None:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
        _CACHE[key] = block_mask = build_block_mask(mask, device, block)
        if len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        return block_mask
    local_key = ("flex_block_mask", *key)
    if local_key not in mask.cache:
        mask.cache[local_key] = build_block_mask(mask, device, block)
    return mask.cache[local_key]


def flex_attention_lse(
    query: torch.Tensor, key: torch.Tensor, value: torch.Tensor, block_mask: BlockMask, scale: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(out [B, H, Sq, Dv] in query dtype, lse [B, H, Sq] fp32)``; GQA through ``enable_gqa``, no K/V copies."""
    out, aux = flex_attention(
        query,
        key,
        value,
        block_mask=block_mask,
        scale=scale,
        enable_gqa=query.shape[1] != key.shape[1],
        return_aux=AuxRequest(lse=True),
    )
    return out, aux.lse
