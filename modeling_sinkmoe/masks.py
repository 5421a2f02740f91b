"""Mask semantics of the ``sink_flex`` backend: mask_mod closures, the mask object, and its analytic block structure.

Mask = causal AND (sliding window OR key < p, the always-visible prefix) AND key padding, in absolute positions,
with transformers' eager window convention (``kv > q - window``). Three pieces live here:

* mask_mod closures ``(b, h, q_idx, kv_idx) -> bool`` in the attention-gym style, combined with FlexAttention's
  ``and_masks``/``or_masks``; they are evaluated on broadcast index tensors (CPU tiles) or inside the FlexAttention
  kernel (CUDA), so they must stay index-based.
* :class:`SinkFlexMask`, what the registered mask function returns instead of a dense tensor: the exact mask_mod
  transformers composed (offsets folded in) plus what we need to derive block sparsity analytically.
* :func:`block_structure`: which (query block, key block) tiles can hold a visible pair (a superset of the mask)
  and which are certainly fully visible, from the window/prefix/offset arithmetic alone, O((S/block)^2) booleans and
  never S x S.

Left out: overlays that unmask keys *outside* causal AND (window OR prefix) (bidirectional image blocks, encoder
masks): the superset would hide them, so :func:`SinkFlexMask` refuses non-causal configs and such overlays must not
be used with this backend. Overlays that only remove keys (packed sequences, and_mask_function) are exact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch.nn.attention.flex_attention import BlockMask, and_masks, or_masks
from transformers import masking_utils

MaskMod = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

__all__ = [
    "SinkFlexMask",
    "and_masks",
    "block_structure",
    "causal_mask",
    "offset_mask",
    "or_masks",
    "padding_mask",
    "prefix_tree_block_mask",
    "prefix_tree_mask",
    "prefix_mask",
    "real_spans",
    "recognize_mask_function",
    "sliding_window_mask",
    "visible_prefix_overlay",
]


def causal_mask(b, h, q_idx, kv_idx):
    return kv_idx <= q_idx


def sliding_window_mask(window: int) -> MaskMod:
    """Keys strictly less than ``window`` positions back, as transformers' ``sliding_window_overlay`` (no causality)."""

    def sliding(b, h, q_idx, kv_idx):
        return kv_idx > q_idx - window

    return sliding


def prefix_mask(prefix: int) -> MaskMod:
    """The always-visible prefix: keys at absolute position < ``prefix`` (no causality)."""

    def prefix_visible(b, h, q_idx, kv_idx):
        return kv_idx < prefix

    return prefix_visible


def visible_prefix_overlay(prefix: int) -> MaskMod:
    """``or_mask_function`` for transformers' mask builders that adds the causal prefix to a sliding layer.

    Models should use this rather than an equivalent lambda: :func:`recognize_mask_function` recognizes it, so the
    backend knows the mask is exactly causal AND (window OR prefix) and skips mask evaluation on fully visible tiles.
    """
    return and_masks(prefix_mask(prefix), causal_mask)


def padding_mask(padding: torch.Tensor) -> MaskMod:
    """``padding[b, kv]`` is True for real tokens; indexed by *local* key index."""

    def not_padding(b, h, q_idx, kv_idx):
        return padding[b, kv_idx]

    return not_padding


def offset_mask(mask_mod: MaskMod, q_offset: int, kv_offset: int) -> MaskMod:
    """Turns a mask_mod on absolute positions into one on local (tensor) indices."""
    if q_offset == 0 and kv_offset == 0:
        return mask_mod

    def shifted(b, h, q_idx, kv_idx):
        return mask_mod(b, h, q_idx + q_offset, kv_idx + kv_offset)

    return shifted


def real_spans(mask: torch.Tensor) -> tuple[list[int], list[int]] | None:
    """`(starts, lengths)` of each row's real tokens in a `[B, L]` padding mask (nonzero = real), or None when some
    row's real tokens are not contiguous."""
    width = mask.shape[1]
    real = mask.bool()
    index = torch.arange(width, device=real.device)
    start = torch.where(real, index, width).amin(1)
    end = torch.where(real, index + 1, 0).amax(1)
    lengths = real.sum(1)
    if not bool((lengths == (end - start).clamp_min(0)).all()):
        return None
    return torch.where(lengths > 0, start, 0).tolist(), lengths.tolist()


def structure_mask(window: int | None, prefix: int) -> MaskMod:
    """causal AND (window OR prefix), absolute positions."""
    if window is None:
        return causal_mask
    if prefix > 0:
        return and_masks(causal_mask, or_masks(sliding_window_mask(window), prefix_mask(prefix)))
    return and_masks(causal_mask, sliding_window_mask(window))


# transformers builds its mask functions from a handful of closures; comparing code objects tells us when the
# composed function is exactly a pattern we can derive analytically (then fully visible tiles need no evaluation).
_HF_AND = masking_utils.and_masks(masking_utils.causal_mask_function).__code__
_HF_OR = masking_utils.or_masks(masking_utils.causal_mask_function).__code__
_HF_SLIDING = masking_utils.sliding_window_overlay(1).__code__
_HF_OFFSET = masking_utils.add_offsets_to_mask_function(masking_utils.causal_mask_function, 0, 0).__code__
_OUR_AND = and_masks(causal_mask).__code__
_OUR_PREFIX = prefix_mask(1).__code__


def _closure(fn) -> dict:
    return dict(zip(fn.__code__.co_freevars, (c.cell_contents for c in fn.__closure__ or ()), strict=True))


def recognize_mask_function(fn: Callable) -> tuple[int | None, int] | None:
    """``(window, prefix)`` if ``fn`` is exactly transformers' causal / sliding-causal mask function, optionally OR-ed
    with :func:`visible_prefix_overlay` (what SinkMoe uses); ``None`` for anything else (then the
    mask_mod is evaluated on every tile). Recognition compares code objects, never behaviour, so a lookalike lambda
    is (safely) not recognized."""
    code = getattr(fn, "__code__", None)
    if fn is masking_utils.causal_mask_function:
        return None, 0
    if code is _HF_OR:
        parts = _closure(fn)["mask_functions"]
        if len(parts) != 2 or (base := recognize_mask_function(parts[0])) is None:
            return None
        prefix = _recognize_prefix_overlay(parts[1])
        return None if prefix is None else (base[0], max(base[1], prefix))
    if code is _HF_AND:
        parts = _closure(fn)["mask_functions"]
        windows = [_closure(p)["sliding_window"] for p in parts if getattr(p, "__code__", None) is _HF_SLIDING]
        rest = [p for p in parts if getattr(p, "__code__", None) is not _HF_SLIDING]
        if len(windows) == 1 and rest == [masking_utils.causal_mask_function]:
            return windows[0], 0
    return None


def _recognize_prefix_overlay(fn) -> int | None:
    if getattr(fn, "__code__", None) is not _OUR_AND:
        return None
    parts = _closure(fn)["mask_mods"]
    prefixes = [_closure(p)["prefix"] for p in parts if getattr(p, "__code__", None) is _OUR_PREFIX]
    rest = [p for p in parts if getattr(p, "__code__", None) is not _OUR_PREFIX]
    return prefixes[0] if len(prefixes) == 1 and rest == [causal_mask] else None


@dataclass(eq=False)
class SinkFlexMask:
    """What ``sink_flex``'s registered mask function hands to the attention layers (instead of an S x S tensor).

    ``mask_mod`` (local indices) is the exact mask: structure AND padding AND, when transformers composed something we
    did not recognize, its own mask function. ``tile_mod`` is what a tile the structure calls fully visible still has
    to evaluate (padding and/or the unrecognized function), or None. ``cache`` holds per-forward derived objects
    (BlockMasks) so that all layers sharing this mask build them once.
    """

    batch_size: int
    q_len: int
    kv_len: int
    q_offset: int
    kv_offset: int
    window: int | None
    prefix: int
    padding: torch.Tensor | None  # [B, kv_len] bool, local key index; None when nothing is padded
    extra: MaskMod | None  # unrecognized composed mask function (local indices), None when recognized
    cache: dict = field(default_factory=dict, repr=False)

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (self.batch_size, 1, self.q_len, self.kv_len)

    @property
    def analytic(self) -> bool:
        """True when the mask is fully described by (offsets, window, prefix, padding)."""
        return self.extra is None

    def _mods(self, structure: bool, kv_multiple: int = 1) -> list[MaskMod]:
        mods = (
            [offset_mask(structure_mask(self.window, self.prefix), self.q_offset, self.kv_offset)] if structure else []
        )
        if self.padding is not None:
            # kernels may evaluate the mask on the ragged tail of the last key block: keep the index in range
            tail = -self.kv_len % kv_multiple
            mods.append(padding_mask(torch.nn.functional.pad(self.padding, (0, tail)) if tail else self.padding))
        if self.extra is not None:
            mods.append(self.extra)
        return mods

    @property
    def mask_mod(self) -> MaskMod:
        return self.mask_mod_for(1)

    def mask_mod_for(self, kv_multiple: int) -> MaskMod:
        """The exact mask_mod, safe to evaluate on key indices up to the next multiple of ``kv_multiple``."""
        mods = self._mods(structure=True, kv_multiple=kv_multiple)
        return mods[0] if len(mods) == 1 else and_masks(*mods)

    @property
    def tile_mod(self) -> MaskMod | None:
        mods = self._mods(structure=False)
        return None if not mods else mods[0] if len(mods) == 1 else and_masks(*mods)

    def block_structure(self, q_block: int, kv_block: int) -> tuple[torch.Tensor, torch.Tensor]:
        return block_structure(
            self.q_len, self.kv_len, self.q_offset, self.kv_offset, self.window, self.prefix, q_block, kv_block
        )


def block_structure(
    q_len: int,
    kv_len: int,
    q_offset: int,
    kv_offset: int,
    window: int | None,
    prefix: int,
    q_block: int,
    kv_block: int,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(any_visible, all_visible)``, both ``[ceil(q_len/q_block), ceil(kv_len/kv_block)]`` bool.

    any_visible is a superset of the tiles holding a visible (q, kv) pair under causal AND (window OR prefix);
    all_visible a subset of the tiles where every in-range pair is visible. Derived from the first/last absolute
    position of each block, so the cost is per tile, not per pair.
    """
    qs = torch.arange(0, q_len, q_block, device=device)
    ks = torch.arange(0, kv_len, kv_block, device=device)
    q0 = (qs + q_offset)[:, None]
    q1 = (torch.clamp(qs + q_block, max=q_len) - 1 + q_offset)[:, None]
    k0 = (ks + kv_offset)[None, :]
    k1 = (torch.clamp(ks + kv_block, max=kv_len) - 1 + kv_offset)[None, :]
    causal_any = k0 <= q1
    causal_all = k1 <= q0
    if window is None:
        return causal_any, causal_all
    # some q in [q0, q1] sees some kv in [k0, k1] within the window  <=>  [q0, q1] meets [k0, k1 + window - 1]
    window_any = causal_any & (q0 <= k1 + window - 1)
    window_all = causal_all & (k0 > q1 - window)
    prefix_any = causal_any & (k0 < prefix)
    prefix_all = causal_all & (k1 < prefix)
    return window_any | prefix_any, window_all | prefix_all


def prefix_tree_mask(position: torch.Tensor, reach: torch.Tensor, window: int | None, prefix: int) -> MaskMod:
    """Attention over a row of token sequences laid out as a prefix tree (depth first, a shared prefix once).

    ``position[i]`` is token i's position in its sequence; ``reach[i]`` is the end of the index range holding token
    i's own node and its subtree (the tokens that continue it). Query q sees key kv iff ``kv <= q < reach[kv]``
    (kv is on q's path to the root), within the window by *position* (``pos[q] - pos[kv] < window``) or
    ``pos[kv] < prefix``, so every path sees exactly what its sequence alone sees. Separate documents are the
    special case of one node each. Indices are local (one row, batch 1).
    """

    def on_path(b, h, q_idx, kv_idx):
        return (kv_idx <= q_idx) & (q_idx < reach[kv_idx])

    if window is None:
        return on_path

    def in_window(b, h, q_idx, kv_idx):
        return (position[q_idx] - position[kv_idx] < window) | (position[kv_idx] < prefix)

    return and_masks(on_path, in_window)


def prefix_tree_block_mask(position: torch.Tensor, reach: torch.Tensor, window: int | None, prefix: int,
                           block: int = 128) -> BlockMask:
    """:func:`prefix_tree_mask` as a ``[1, 1, L, L]`` BlockMask, its block tables from per-block ranges of index,
    position and reach (O((L/block)^2) booleans, never L x L): a tile is visited when some pair in it may be
    visible, and marked fully visible only when every pair is."""
    length = position.shape[0]
    pad = -length % block

    def ranges(t: torch.Tensor, fill_lo: int, fill_hi: int) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.nn.functional.pad(t, (0, pad), value=fill_lo).view(-1, block).amin(1)
        hi = torch.nn.functional.pad(t, (0, pad), value=fill_hi).view(-1, block).amax(1)
        return lo, hi

    big = 1 << 40
    index = torch.arange(length, device=position.device)
    i_lo, i_hi = ranges(index, big, -1)  # padded tail: no index, so it never widens a range
    p_lo, p_hi = ranges(position, big, -big)
    r_lo, r_hi = ranges(reach, big, -1)
    q, k = (slice(None), None), (None, slice(None))
    any_visible = (i_lo[k] <= i_hi[q]) & (i_lo[q] < r_hi[k])
    all_visible = (i_hi[k] <= i_lo[q]) & (i_hi[q] < r_lo[k])
    if window is not None:
        any_visible &= (p_lo[q] - p_hi[k] < window) | (p_lo[k] < prefix)
        all_visible &= (p_hi[q] - p_lo[k] < window) | (p_hi[k] < prefix)
    partial = any_visible & ~all_visible

    def tables(dense: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        counts = dense.sum(-1, dtype=torch.int32)
        order = torch.argsort((~dense).to(torch.int8), dim=-1, stable=True).to(torch.int32)  # visible blocks first
        return counts[None, None], order[None, None]

    # kernels may evaluate the mask on the ragged tail of the last key block (and flex on the sink's slot after it)
    tail = pad + block
    mask_mod = prefix_tree_mask(torch.nn.functional.pad(position, (0, tail), value=big),
                                torch.nn.functional.pad(reach, (0, tail), value=0), window, prefix)
    return BlockMask.from_kv_blocks(*tables(partial), *tables(all_visible), BLOCK_SIZE=block, mask_mod=mask_mod,
                                    seq_lengths=(length, length))
