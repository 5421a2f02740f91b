"""Mask semantics of ``sink_flex``: every mask_mod it uses, and :class:`SinkFlexMask`, the mask object.

Mask = causal AND (sliding window OR key < p, the always-visible prefix) AND key padding, in absolute positions,
with transformers' eager window convention (``kv > q - window``). mask_mods are closures
``(b, h, q_idx, kv_idx) -> bool`` in the attention-gym style, combined with FlexAttention's ``and_masks`` /
``or_masks``; they are evaluated on broadcast index tensors (CPU tiles) or inside the FlexAttention kernel (CUDA),
so they stay index-based. Which tiles a mask can see is block arithmetic, in :mod:`.blocks`.

Left out: overlays that unmask keys *outside* causal AND (window OR prefix) (bidirectional image blocks, encoder
masks): block skipping would hide them, so the registered mask function refuses non-causal configs and such
overlays must not be used with this backend. Overlays that only remove keys (packed sequences) are exact.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch.nn.attention.flex_attention import and_masks, or_masks
from transformers import masking_utils

MaskMod = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]

__all__ = [
    "MaskMod",
    "all_true",
    "SinkFlexMask",
    "VisiblePrefix",
    "and_masks",
    "causal_mask",
    "data_mask",
    "is_standard_mask_function",
    "left_padded_prefix_start",
    "offset_mask",
    "or_masks",
    "padding_mask",
    "prefix_mask",
    "prefix_tree_mask",
    "real_key_spans",
    "real_spans",
    "sliding_window_mask",
    "structure_mask",
    "visible_prefix_length",
]


def visible_prefix_length(config) -> int:
    """The always-visible prefix of a model's sliding layers: ``config.visible_prefix_length``, 0 when the config
    has none. The one place the backend (and the packer) reads it."""
    return int(getattr(config, "visible_prefix_length", 0) or 0)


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


@dataclass(frozen=True)
class VisiblePrefix:
    """``or_mask_function`` for transformers' sliding mask builder that adds the causal prefix of ``prefix`` keys:
    each row's first ``prefix`` real tokens.

    A model with ``config.visible_prefix_length`` passes ``VisiblePrefix(config.visible_prefix_length)``; eager
    evaluates it like any overlay, and ``sink_flex`` knows from its type that the mask is exactly causal AND
    (window OR prefix), so fully visible tiles need no mask evaluation. A left-padded batch passes ``start``, each
    row's first real key index, so that a row sees the prefix it has alone (a batched decode stacks caches of unequal
    lengths that way); ``sink_flex`` then evaluates the overlay exactly, on the tiles that the window and the first
    (latest start + prefix) keys cover (:func:`left_padded_prefix_start`).
    """

    prefix: int
    start: torch.Tensor | None = None  # [B] index of each row's first real key; None: every row starts at 0

    def __call__(self, b, h, q_idx, kv_idx):
        position = kv_idx if self.start is None else kv_idx - self.start[b]
        return (position < self.prefix) & (kv_idx <= q_idx)


def padding_mask(padding: torch.Tensor) -> MaskMod:
    """``padding[b, kv]`` is True for real tokens; indexed by *local* key index."""

    def real_key(b, h, q_idx, kv_idx):
        return padding[b, kv_idx]

    return real_key


def offset_mask(mask_mod: MaskMod, q_offset: int, kv_offset: int) -> MaskMod:
    """Turns a mask_mod on absolute positions into one on local (tensor) indices."""
    if q_offset == 0 and kv_offset == 0:
        return mask_mod

    def shifted(b, h, q_idx, kv_idx):
        return mask_mod(b, h, q_idx + q_offset, kv_idx + kv_offset)

    return shifted


def structure_mask(window: int | None, prefix: int) -> MaskMod:
    """causal AND (window OR prefix), absolute positions."""
    if window is None:
        return causal_mask
    if prefix > 0:
        return and_masks(causal_mask, or_masks(sliding_window_mask(window), prefix_mask(prefix)))
    return and_masks(causal_mask, sliding_window_mask(window))


def data_mask(params: torch.Tensor, rows: torch.Tensor, extra: MaskMod | None) -> MaskMod:
    """:func:`structure_mask` AND real key AND ``extra``, or the sink slot, with every bound read from tensors, so
    that one compiled graph serves all lengths, offsets, windows and paddings (the CUDA kernel's mask).

    ``params`` int32 [7]: q_offset, kv_offset, window, prefix, q_len, kv_len, sink index (-1: none); ``rows`` int32
    [B, 2]: row b's real keys are local indices ``[start, end)``.
    """

    def sink_flex_mask(b, h, q_idx, kv_idx):
        q_pos, kv_pos = q_idx + params[0], kv_idx + params[1]
        visible = (kv_pos <= q_pos) & ((kv_pos > q_pos - params[2]) | (kv_pos < params[3]))
        visible = visible & (kv_idx >= rows[b, 0]) & (kv_idx < rows[b, 1])
        if extra is not None:  # kernels evaluate ragged tails and the sink slot too: keep its tensor reads in range
            q_safe = torch.clamp(q_idx, max=params[4] - 1)
            kv_safe = torch.clamp(kv_idx, max=params[5] - 1)
            visible = visible & extra(b, h, q_safe, kv_safe)
        return visible | (kv_idx == params[6])

    return sink_flex_mask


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


def all_true(mask: torch.Tensor) -> bool:
    """``bool(mask.all())`` for a bool tensor, one host sync: read as bytes, whose min is 0 iff some entry is False.
    PyTorch's CPU ``all`` on bool ran at ~2.5 GB/s here (53 us for a 16 x 8K padding mask, 4.6 us this way), and
    decode builds two such masks a step."""
    return mask.numel() == 0 or bool(mask.view(torch.uint8).min())


def real_key_spans(padding: torch.Tensor) -> torch.Tensor | None:
    """``[B, 2]`` int64 ``[start, end)`` of each row's real tokens in a ``[B, L]`` padding mask (nonzero = real;
    ``[0, 0]`` for a row without any), or None when some row's real tokens are not contiguous (one host sync)."""
    width = padding.shape[1]
    real = padding.bool()
    index = torch.arange(width, device=real.device)
    start = torch.where(real, index, width).amin(-1)
    end = torch.where(real, index + 1, 0).amax(-1)
    if not bool((real.sum(-1) == (end - start).clamp_min(0)).all()):
        return None
    return torch.stack([torch.minimum(start, end), end], -1)


def real_spans(padding: torch.Tensor) -> tuple[list[int], list[int]] | None:
    """:func:`real_key_spans` on the host: ``(starts, lengths)`` per row, or None when a row has holes."""
    spans = real_key_spans(padding)
    if spans is None:
        return None
    starts, ends = spans.T.tolist()
    return starts, [e - s for s, e in zip(starts, ends, strict=True)]


# transformers composes its mask functions from a handful of closures. Comparing code objects tells us when the
# composed function is exactly causal or sliding-causal (optionally OR-ed with a VisiblePrefix), i.e. that nothing
# else was composed in; the window and the prefix themselves arrive as data (`local_size`, the config).
_HF_AND = masking_utils.and_masks(masking_utils.causal_mask_function).__code__
_HF_OR = masking_utils.or_masks(masking_utils.causal_mask_function).__code__
_HF_SLIDING = masking_utils.sliding_window_overlay(1).__code__


def _composed_of(fn) -> list | None:
    """The parts transformers' ``and_masks`` / ``or_masks`` closed over (their one closure variable)."""
    cells = dict(zip(fn.__code__.co_freevars, (c.cell_contents for c in fn.__closure__ or ()), strict=True))
    return list(cells.get("mask_functions", ())) or None


def _prefix_overlay(fn: Callable, prefix: int) -> VisiblePrefix | None:
    """The ``VisiblePrefix(prefix, ...)`` that ``fn`` ORs onto transformers' sliding-causal function, or None when
    ``fn`` is anything else."""
    parts = _composed_of(fn) if getattr(fn, "__code__", None) is _HF_OR else None
    overlay = parts[1] if parts and len(parts) == 2 else None
    if isinstance(overlay, VisiblePrefix) and overlay.prefix == prefix and is_standard_mask_function(parts[0], True, 0):
        return overlay
    return None


def is_standard_mask_function(fn: Callable, sliding: bool, prefix: int) -> bool:
    """True when ``fn`` is exactly transformers' causal mask function (``sliding`` False) or its sliding-causal one,
    OR-ed with ``VisiblePrefix(prefix)`` when ``prefix`` > 0: then the mask is fully described by (window, prefix,
    offsets, padding). Anything else (packed sequences, custom overlays, a lookalike lambda, a left-padded batch's
    per-row prefix) is False and is evaluated exactly on every visited tile."""
    if prefix and sliding:
        overlay = _prefix_overlay(fn, prefix)
        return overlay is not None and overlay.start is None
    if not sliding:
        return fn is masking_utils.causal_mask_function
    parts = _composed_of(fn) if getattr(fn, "__code__", None) is _HF_AND else None
    return parts is not None and len(parts) == 2 and getattr(parts[0], "__code__", None) is _HF_SLIDING and \
        parts[1] is masking_utils.causal_mask_function


def left_padded_prefix_start(fn: Callable, sliding: bool, prefix: int) -> int | None:
    """The latest first-real-key index of a standard sliding mask function OR-ed with ``VisiblePrefix(prefix, start)``
    (a left-padded batch), or None for any other function. Every row's prefix then lies in the first
    ``prefix + start`` keys, which bounds the tiles to visit; the function itself is evaluated exactly."""
    overlay = _prefix_overlay(fn, prefix) if sliding and prefix else None
    return None if overlay is None or overlay.start is None else int(overlay.start.max())


@dataclass(eq=False)
class SinkFlexMask:
    """What ``sink_flex``'s registered mask function hands to the attention layers (instead of an S x S tensor).

    The exact mask is structure (offsets, window, prefix) AND padding AND ``extra`` (a composed mask function we did
    not recognize, local indices). ``cache`` holds per-forward derived objects (block structure, plans, tables) so
    that all layers sharing this mask build them once.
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
        """What a tile the structure calls fully visible still has to evaluate (padding, ``extra``), or None."""
        mods = self._mods(structure=False)
        return None if not mods else mods[0] if len(mods) == 1 else and_masks(*mods)
