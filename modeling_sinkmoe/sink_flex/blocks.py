"""Block arithmetic of ``sink_flex``: which (query block, key block) tiles a mask can see, computed once per mask
and emitted in the forms the kernels read.

A mask's *block structure* is a pair of ``[n_q, n_kv]`` bools: ``any`` (a superset of the tiles holding a visible
pair) and ``all`` (a subset of the tiles where every pair is visible). It comes from per-block ranges of positions
(causal / window / prefix arithmetic, or a prefix tree's index, position and reach), O((S/block)^2) booleans and
never S x S. Three emitters turn it into what a kernel reads: :func:`plan` (the blockwise kernel's runs of key
chunks per query block), :func:`flex_tables` (FlexAttention's kv- and q-major tables, via :func:`tile_kinds` with
the sink's slot) and :func:`prefix_tree_block_mask` (a BlockMask for the packer's prefix-tree rows).

Left out: per-head structure (every mask here broadcasts over heads).
"""

from __future__ import annotations

import torch
from torch.nn.attention.flex_attention import BlockMask

from .masks import SinkFlexMask, all_true, prefix_tree_mask, real_spans

__all__ = [
    "EVERY_ROW",
    "Band",
    "band_parts",
    "batched_decode_parts",
    "Plan",
    "block_mask_structure",
    "block_structure",
    "flex_tables",
    "ordered",
    "plan",
    "plan_for",
    "PrefixTreeBlockMask",
    "Parts",
    "prefix_tree_block_mask",
    "prefix_tree_structure",
    "structure",
    "tile_kinds",
    "mask_parts",
    "tree_band_parts",
    "tree_parts",
    "with_sink_block",
]

Plan = list[tuple[int, int, list[tuple[int, int, bool]]]]  # (q0, q1, [(k0, k1, fully_visible), ...])
_FAR = 1 << 40  # beyond any index or position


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
    """``(any, all)`` of causal AND (window OR prefix), both ``[ceil(q_len/q_block), ceil(kv_len/kv_block)]``,
    from the first/last absolute position of each block."""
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


def structure(mask: SinkFlexMask, q_block: int, kv_block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`block_structure` of a :class:`SinkFlexMask`, cached on it (its layers share one computation)."""
    key = ("structure", q_block, kv_block)
    if key not in mask.cache:
        mask.cache[key] = block_structure(mask.q_len, mask.kv_len, mask.q_offset, mask.kv_offset, mask.window,
                                          mask.prefix, q_block, kv_block)
    return mask.cache[key]


def prefix_tree_structure(position: torch.Tensor, reach: torch.Tensor, window: int | None, prefix: int,
                          block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(any, all)`` of :func:`~.masks.prefix_tree_mask` over square blocks, from per-block ranges of index,
    position and reach."""
    pad = -position.shape[0] % block

    def ranges(t: torch.Tensor, fill_lo: int, fill_hi: int) -> tuple[torch.Tensor, torch.Tensor]:
        lo = torch.nn.functional.pad(t, (0, pad), value=fill_lo).view(-1, block).amin(1)
        hi = torch.nn.functional.pad(t, (0, pad), value=fill_hi).view(-1, block).amax(1)
        return lo, hi

    index = torch.arange(position.shape[0], device=position.device)
    i_lo, i_hi = ranges(index, _FAR, -1)  # padded tail: no index, so it never widens a range
    p_lo, p_hi = ranges(position, _FAR, -_FAR)
    r_lo, r_hi = ranges(reach, _FAR, -1)
    q, k = (slice(None), None), (None, slice(None))
    any_visible = (i_lo[k] <= i_hi[q]) & (i_lo[q] < r_hi[k])
    all_visible = (i_hi[k] <= i_lo[q]) & (i_hi[q] < r_lo[k])
    if window is not None:
        any_visible &= (p_lo[q] - p_hi[k] < window) | (p_lo[k] < prefix)
        all_visible &= (p_hi[q] - p_lo[k] < window) | (p_hi[k] < prefix)
    return any_visible, all_visible


def block_mask_structure(block_mask: BlockMask) -> tuple[torch.Tensor, torch.Tensor]:
    """``(any, all)`` ``[B, H, n_q, n_kv]`` of a user BlockMask: its visited tiles, and those it marks full."""
    any_visible = block_mask.to_dense().bool()
    if block_mask.full_kv_num_blocks is None:
        return any_visible, torch.zeros_like(any_visible)
    full = BlockMask.from_kv_blocks(block_mask.full_kv_num_blocks, block_mask.full_kv_indices,
                                    BLOCK_SIZE=block_mask.BLOCK_SIZE, seq_lengths=block_mask.seq_lengths)
    return any_visible, full.to_dense().bool()


# ----------------------------------------------------------------------------------------------------------------
# Emitters


def ordered(dense: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Block-level ``[..., n, m]`` bool -> (``num_blocks [..., n]``, ``indices [..., n, m]``) int32, visible first:
    FlexAttention's table format."""
    num = dense.sum(-1, dtype=torch.int32)
    idx = torch.argsort((~dense).to(torch.int8), dim=-1, stable=True).to(torch.int32)
    return num, idx


def flex_tables(partial: torch.Tensor, full: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The 8 BlockMask tables (kv-major for the forward, q-major for the backward) from ``[B, H, n_q, n_kv]``."""
    return (*ordered(partial), *ordered(full), *ordered(partial.transpose(-1, -2)), *ordered(full.transpose(-1, -2)))


def tile_kinds(mask: SinkFlexMask, sink: bool, demote: bool, block: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(partial, full)`` [n_q, n_kv] bool over the keys plus the sink slot: which tiles flex visits with the
    mask_mod and which without it. ``demote`` (padding or an extra mask_mod) makes every visited tile partial."""
    any_vis, all_vis = (t.clone() for t in structure(mask, block, block))
    if sink:
        any_vis, all_vis = with_sink_block(any_vis, all_vis, mask.kv_len, block)
    if (mask.kv_len + int(sink)) % block:  # ragged last key block: the kernel's bounds and the mask_mod handle it
        all_vis[:, -1] = False
    if demote:
        all_vis = torch.zeros_like(all_vis)
    return any_vis & ~all_vis, all_vis


def with_sink_block(visited: torch.Tensor, full: torch.Tensor, kv_len: int, kv_block: int):
    """``(visited, full)`` ``[..., n_q, n_kv]`` with the sink's key slot at index ``kv_len``: a key block more when the
    slot opens one; every query visits the slot's block, with the mask_mod (the block also holds real keys or
    padding)."""
    grow = -(-(kv_len + 1) // kv_block) - visited.shape[-1]
    visited, full = (torch.nn.functional.pad(t, (0, max(grow, 0))) for t in (visited, full))
    visited[..., kv_len // kv_block] = True
    full[..., kv_len // kv_block] = False
    return visited, full


def plan(any_vis: torch.Tensor, all_vis: torch.Tensor, q_block: int, kv_block: int, q_len: int, kv_len: int,
         kv_chunk: int) -> Plan:
    """Per query block, the runs of visible key blocks, split where full/partial changes and at ``kv_chunk`` keys
    (the blockwise kernel's schedule)."""
    max_run = max(1, kv_chunk // kv_block)
    out: Plan = []
    for i, (row_any, row_all) in enumerate(zip(any_vis.tolist(), all_vis.tolist(), strict=True)):
        chunks: list[tuple[int, int, bool]] = []
        start = None
        for j in range(len(row_any) + 1):
            vis = j < len(row_any) and row_any[j]
            if start is not None and (not vis or row_all[j] != row_all[start] or j - start == max_run):
                chunks.append((start * kv_block, min(j * kv_block, kv_len), row_all[start]))
                start = None
            if vis and start is None:
                start = j
        out.append((i * q_block, min((i + 1) * q_block, q_len), chunks))
    return out


def plan_for(mask: SinkFlexMask, q_block: int, kv_block: int, kv_chunk: int) -> Plan:
    """:func:`plan` of a :class:`SinkFlexMask`, cached on it; key blocks that are padding in every row are dropped,
    and with few queries (decode) the key chunks grow so that a tile holds as many scores as a full one."""
    key = ("plan", q_block, kv_block, kv_chunk)
    if key not in mask.cache:
        any_vis, all_vis = structure(mask, q_block, kv_block)
        if mask.padding is not None:
            n_kv = any_vis.shape[1]
            padded = torch.nn.functional.pad(mask.padding, (0, n_kv * kv_block - mask.kv_len))
            any_vis = any_vis & padded.view(padded.shape[0], n_kv, kv_block).any(-1).any(0).cpu()
        chunk = max(kv_chunk, q_block * kv_chunk // min(q_block, mask.q_len) // kv_block * kv_block)
        mask.cache[key] = plan(any_vis, all_vis, q_block, kv_block, mask.q_len, mask.kv_len, chunk)
    return mask.cache[key]


# Attention as dense parts, for kernels that run each part as one dense call and merge them by lse: for each
# segment of queries, (batch rows, first query, end query, [(first key, end key, causal), ...]). ``causal`` is
# top-left aligned, as the kernels' is: query q0 + i sees keys up to k0 + i. A :class:`Band` in its place is a
# sliding window's band: query q0 + i sees key k0 + j iff ``offset - window < j - i <= offset``.
Parts = list[tuple[slice, int, int, list[tuple[int, int, "bool | Band"]]]]
EVERY_ROW = slice(None)  # a part over every row of the batch


class Band(tuple):
    """``(offset, window)`` of a band span (see ``Parts``): a chunk of queries over its window's keys."""

    @property
    def offset(self) -> int:
        return self[0]

    @property
    def window(self) -> int:
        return self[1]


# Queries per band part: a part reads (chunk + window - 1) keys per query where the band needs only `window`, and
# each part is one kernel call. Measured on this project's CPU (see README, sink_flex section).
BAND_CHUNK = 64


def band_parts(row: slice, start: int, first: int, end: int, window: int, q_offset: int) -> Parts:
    """The queries ``[first, end)`` of a row whose real keys are ``[start, end)`` under a sliding window, as band
    parts of ``BAND_CHUNK`` queries each, positions local (``q_offset``: the position of query 0)."""
    parts: Parts = []
    for c0 in range(first, end, BAND_CHUNK):
        c1, k0 = min(c0 + BAND_CHUNK, end), max(start, c0 - window + 1)
        parts.append((row, c0 - q_offset, c1 - q_offset, [(k0, c1, Band((c0 - k0, window)))]))
    return parts


def tree_parts(reach: torch.Tensor) -> Parts:
    """A windowless prefix-tree row (:func:`~.masks.prefix_tree_mask`, batch 1) as dense parts: each run ``[q0, q1)``
    of equal reach (a node, or a node and its only child) sees the runs on its path to the root in full, and itself
    causally.

    Why runs are enough: subtrees are nested index ranges, so a key before the run has a reach either <= q0 (not on
    the path of any query in the run) or >= q1 (on the path of all of them). Ancestors come from a depth-first
    stack; adjacent ones merge into one key span.
    """
    values = reach.tolist()
    parts: Parts = []
    path: list[tuple[int, int, int]] = []  # (first, end, reach) of the runs on the current run's path
    start = 0
    for i in range(1, len(values) + 1):
        if i < len(values) and values[i] == values[start]:
            continue
        while path and path[-1][2] <= start:
            path.pop()
        spans: list[tuple[int, int, bool]] = []
        for k0, k1, _ in path:
            if spans and spans[-1][1] == k0:
                spans[-1] = (spans[-1][0], k1, False)
            else:
                spans.append((k0, k1, False))
        parts.append((EVERY_ROW, start, i, [*spans, (start, i, True)]))
        path.append((start, i, values[start]))
        start = i
    return parts


def mask_parts(mask: SinkFlexMask) -> Parts | None:
    """An analytic mask whose queries are its last keys (training, prefill after a cache, decode) as dense parts, or
    None: each row's real keys before its first real query in full, then the queries' own keys causally. A window
    shorter than the keys leaves a band: for a single query (decode) its window and the visible prefix before it;
    for more, chunks of queries over their windows' keys (:func:`band_parts`; not with a visible prefix, whose keys
    a chunk's band would cut). Cached on the mask (its layers share it)."""
    if "parts" not in mask.cache:
        mask.cache["parts"] = _mask_parts(mask)
    return mask.cache["parts"]


def _mask_parts(mask: SinkFlexMask) -> Parts | None:
    q_len, kv_len, q_offset = mask.q_len, mask.kv_len, mask.q_offset
    window = mask.window if mask.window is not None and mask.window < kv_len else None  # else it never bites
    if not mask.analytic or mask.kv_offset or q_offset + q_len != kv_len:
        return None
    band = window is not None and q_len > 1
    if band and mask.prefix:  # prefix keys inside a chunk's band would be cut by its window
        return None
    rows = [(EVERY_ROW, 0, kv_len)]
    if mask.padding is not None:
        if (spans := real_spans(mask.padding)) is None:
            return None
        rows = [(slice(b, b + 1), s, s + n) for b, (s, n) in enumerate(zip(*spans, strict=True))]
    parts: Parts = []
    for row, start, end in rows:
        first = max(start, q_offset)  # the first real query's position
        if first >= end:
            continue
        if band:
            parts += band_parts(row, start, first, end, window, q_offset)
            continue
        if window is None and end - first == 1:  # one real query: it sees every real key
            spans = [(start, end, False)]
        elif window is None:
            spans = [(start, first, False)] if first > start else []
            spans.append((first, end, True))
        else:  # one query, at position q_offset
            spans = _window_spans(start, q_offset, window, mask.prefix)
        parts.append((row, first - q_offset, end - q_offset, spans))
    if band and len(rows) > 1:
        per_row = [[part[1:] for part in parts if part[0] == row] for row, _, _ in rows]
        if all(row_parts == per_row[0] for row_parts in per_row):  # every row's band reads real keys only
            return [(EVERY_ROW, *part) for part in per_row[0]]
    return parts


def _window_spans(start: int, q_offset: int, window: int, prefix: int) -> list[tuple[int, int, bool]]:
    """The key spans of one query at ``q_offset`` under a window, its row's real keys from ``start`` on: the
    visible prefix before the window, then the window."""
    low = max(start, q_offset - window + 1)
    spans = [(start, min(prefix, low), False)] if min(prefix, low) > start else []
    return [*spans, (low, q_offset + 1, False)]


def batched_decode_parts(mask: SinkFlexMask, batch_size: int) -> Parts | None:
    """A batched decode step as one part over every row when each row sees the same keys, else None.

    A sliding layer's step sees every row's last window (and the first ``prefix`` keys): when those keys are real in
    every row, the part follows from the lengths, without each row's span of real keys (a host sync over the whole
    padding mask, about half of such a call's time). Otherwise the rows must have the same padding for their parts to
    match. Cached on the mask (its layers share it)."""
    if ("decode parts", batch_size) not in mask.cache:
        mask.cache[("decode parts", batch_size)] = _batched_decode_parts(mask, batch_size)
    return mask.cache[("decode parts", batch_size)]


def _batched_decode_parts(mask: SinkFlexMask, batch_size: int) -> Parts | None:
    window, kv_len, q_offset = mask.window, mask.kv_len, mask.q_offset
    one_query = mask.analytic and not mask.kv_offset and mask.q_len == 1 and q_offset + 1 == kv_len
    if one_query and window is not None and window < kv_len:
        spans = _window_spans(0, q_offset, window, mask.prefix)
        if mask.padding is None or all(all_true(mask.padding[:, k0:k1]) for k0, k1, _ in spans):
            return [(EVERY_ROW, 0, 1, spans)]
    if mask.padding is not None and not all_true(mask.padding == mask.padding[:1]):
        return None  # rows padded differently: each sees other keys
    parts = mask_parts(mask)
    if parts and len(parts) == 1 and parts[0][0] == EVERY_ROW:  # no padding: already one part
        return parts
    if not parts or len(parts) != batch_size or any(part[1:] != parts[0][1:] for part in parts):
        return None
    return [(EVERY_ROW, *parts[0][1:])]


def tree_band_parts(reach: torch.Tensor, position: torch.Tensor, window: int) -> Parts:
    """A prefix-tree row under a sliding window (no visible prefix) as band parts: each run of :func:`tree_parts`
    in chunks of ``BAND_CHUNK`` queries, each chunk over the keys on its path whose positions its window reaches.

    Along a path positions are consecutive (a node continues its parent), and so are they inside each span of
    :func:`tree_parts` (adjacent ancestors merge only when one continues the other), so a span clipped to the window
    is one :class:`Band` whose offset is the position gap from its first key to the chunk's first query."""
    positions = position.tolist()
    parts: Parts = []
    for rows, q0, q1, spans in tree_parts(reach):
        for c0 in range(q0, q1, BAND_CHUNK):
            c1, lowest = min(c0 + BAND_CHUNK, q1), positions[c0] - window + 1
            chunk = []
            for k0, k1, causal in spans:
                k1 = c1 if causal else k1  # the run's own keys: up to the chunk's last query
                k0 = max(k0, k0 + lowest - positions[k0])
                if k0 < k1:
                    chunk.append((k0, k1, Band((positions[c0] - positions[k0], window))))
            parts.append((rows, c0, c1, chunk))
    return parts


class PrefixTreeBlockMask(BlockMask):
    """A :func:`prefix_tree_block_mask`: a BlockMask that also carries its row's tree as dense parts
    (:func:`tree_parts`, :func:`tree_band_parts` under a window), for kernels that run it that way; ``parts`` is None
    where a visible prefix and a window both bite."""

    parts: Parts | None = None


def prefix_tree_block_mask(position: torch.Tensor, reach: torch.Tensor, window: int | None, prefix: int,
                           block: int = 128) -> PrefixTreeBlockMask:
    """:func:`~.masks.prefix_tree_mask` as a ``[1, 1, L, L]`` BlockMask: a tile is visited when some pair in it may
    be visible, and marked full only when every pair is."""
    length = position.shape[0]
    any_vis, all_vis = prefix_tree_structure(position, reach, window, prefix, block)
    tables = (t[None, None] for t in (*ordered(any_vis & ~all_vis), *ordered(all_vis)))
    # kernels may evaluate the mask on the ragged tail of the last key block (and flex on the sink's slot after it)
    tail = -length % block + block
    mask_mod = prefix_tree_mask(torch.nn.functional.pad(position, (0, tail), value=_FAR),
                                torch.nn.functional.pad(reach, (0, tail), value=0), window, prefix)
    mask = PrefixTreeBlockMask.from_kv_blocks(*tables, BLOCK_SIZE=block, mask_mod=mask_mod,
                                              seq_lengths=(length, length))
    if window is None or length == 0 or int(position.max()) < window:  # the window never bites: path only
        mask.parts = tree_parts(reach)
    elif not prefix:
        mask.parts = tree_band_parts(reach, position, window)
    return mask
