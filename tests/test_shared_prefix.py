"""Batched decode that reads each group's shared keys once (`sink_flex.shared_prefix`), against the fp64 reference.

The layout is what `CachedGenerate` builds: rows left-padded to one width, groups whose first keys are copies of one
snapshot, rows in no group. The reference attends every row's own keys, copies included; the kernel must give the
same result while reading only the source row's copy (the other copies are overwritten with garbage to show it).
"""

import pytest
import torch
from sink_reference import reference_attention, reference_visible

from modeling_sinkmoe.sink_flex import SharedPrefix, SinkFlexMask, attention, shared_prefix, sink_flex_attention_forward

D = 16


class _Module(torch.nn.Module):
    def __init__(self, heads, kv_heads):
        super().__init__()
        self.num_key_value_groups = heads // kv_heads
        self.config = type("Config", (), {})()


LAYOUTS = {  # the groups' rows and shared spans
    "rows alone": [([0, 2, 5], 40), ([1, 3], 25)],
    "every row in a group": [([0, 2, 5, 4], 40), ([1, 3, 6], 25)],
    "consecutive rows": [([1, 2, 3], 40), ([4, 5], 25)],  # as CachedGenerate lays groups out: indexed by slices
}


def _batch(queries, layout="rows alone", heads=4, kv_heads=2, seed=0):
    """7 rows in groups (:data:`LAYOUTS`: a 40-key and a 25-key shared span), the other rows alone; own keys 9-30 a
    row (rows 4 and 6: 11 more), and one hole in row 6's own keys."""
    g = torch.Generator().manual_seed(seed)
    groups = LAYOUTS[layout]
    prefix_of = {r: n for rows, n in groups for r in rows}
    own = torch.randint(9, 31, (7,), generator=g)
    cached = torch.tensor([prefix_of.get(r, 0) for r in range(7)]) + own + 11 * torch.tensor([0, 0, 0, 0, 1, 0, 1])
    width = int(cached.max())
    pads = (width - cached).tolist()
    kv_len = width + queries
    q = torch.randn(7, heads, queries, D, generator=g)
    k = torch.randn(7, kv_heads, kv_len, D, generator=g)
    v = torch.randn(7, kv_heads, kv_len, D, generator=g)
    own_start = torch.tensor(pads)
    spans = []
    for rows, n in groups:
        source = rows[0]
        for r in rows:  # every member holds a copy of the source's span, as a stacked cache does
            k[r, :, pads[r]: pads[r] + n] = k[source, :, pads[source]: pads[source] + n]
            v[r, :, pads[r]: pads[r] + n] = v[source, :, pads[source]: pads[source] + n]
            own_start[r] += n
        spans.append((torch.tensor(rows), source, pads[source], pads[source] + n))
    padding = torch.arange(kv_len)[None] >= torch.tensor(pads)[:, None]
    padding[6, width - 2] = False  # a hole in row 6's own keys: the mask, not only own_start, hides keys
    layout = SharedPrefix(tuple(spans), own_start)
    return q, k, v, padding, layout, groups, pads


def _garbage_in_copies(k, v, groups, pads):
    """Overwrite every member's copy but the source's: a kernel that read them per row would be wrong."""
    k, v = k.clone(), v.clone()
    for rows, n in groups:
        for r in rows[1:]:
            k[r, :, pads[r]: pads[r] + n] = 1e3  # masked in the call over own keys: 0 weight, finite
            v[r, :, pads[r]: pads[r] + n] = -1e3
    return k, v


@pytest.mark.parametrize("queries", [1, 3])
@pytest.mark.parametrize("with_sinks", [True, False])
@pytest.mark.parametrize("layout_name", list(LAYOUTS))
def test_shared_prefix_decode_matches_the_reference_reading_one_copy(queries, with_sinks, layout_name, monkeypatch):
    q, k, v, padding, layout, groups, pads = _batch(queries, layout_name)
    assert isinstance(layout.group_rows[0], slice) == (layout_name == "consecutive rows")
    sinks = torch.randn(4, generator=torch.Generator().manual_seed(1)) if with_sinks else None
    kv_len = k.shape[2]
    mask = SinkFlexMask(7, queries, kv_len, kv_len - queries, 0, None, 0, padding, None)
    ref = reference_attention(q, k, v, reference_visible(queries, kv_len, kv_len - queries, 0, None, 0, padding),
                              sinks, scale=0.3).transpose(1, 2)
    ran, real = [], attention.flash_shared_prefix
    monkeypatch.setattr(attention, "flash_shared_prefix", lambda *a: ran.append("shared") or real(*a))
    k_bad, v_bad = _garbage_in_copies(k, v, groups, pads)
    with torch.no_grad(), shared_prefix(layout):
        out, _ = sink_flex_attention_forward(_Module(4, 2), q, k_bad, v_bad, mask, scaling=0.3, s_aux=sinks)
    assert ran == ["shared"]
    assert (out.double() - ref).abs().max() < 1e-5
    with torch.no_grad():  # outside the context the same call reads every row's own copy
        plain, _ = sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, scaling=0.3, s_aux=sinks)
    assert ran == ["shared"] and (plain.double() - ref).abs().max() < 1e-5


@pytest.mark.parametrize("with_sinks", [True, False])
def test_a_query_that_sees_none_of_its_own_keys_gets_the_shared_span_alone(with_sinks, monkeypatch):
    """Row 2 (in a group) with every own key padded sees only its shared span; row 4 (alone) sees no key at all.
    The kernel gives such a query lse 0 where the merge needs -inf (found by differential fuzzing)."""
    q, k, v, padding, layout, _, _ = _batch(1)
    padding[2, int(layout.own_start[2]):] = False
    padding[4] = False
    sinks = torch.randn(4, generator=torch.Generator().manual_seed(1)) if with_sinks else None
    kv_len = k.shape[2]
    mask = SinkFlexMask(7, 1, kv_len, kv_len - 1, 0, None, 0, padding, None)
    ref = reference_attention(q, k, v, reference_visible(1, kv_len, kv_len - 1, 0, None, 0, padding), sinks,
                              scale=0.3).transpose(1, 2)
    ran, real = [], attention.flash_shared_prefix
    monkeypatch.setattr(attention, "flash_shared_prefix", lambda *a: ran.append("shared") or real(*a))
    with torch.no_grad(), shared_prefix(layout):
        out, _ = sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, scaling=0.3, s_aux=sinks)
    assert ran == ["shared"] and ref[4].abs().max() == 0
    assert (out.double() - ref).abs().max() < 1e-5


def test_a_copy_of_shared_keys_holding_padding_is_refused_at_the_layouts_first_call():
    """The kernel reads the source's span for every member, so a member's copy must be real keys throughout."""
    q, k, v, padding, layout, groups, pads = _batch(1)
    row = groups[0][0][1]
    padding[row, pads[row] + 3] = False  # inside row 2's copy of the 40-key span
    kv_len = k.shape[2]
    mask = SinkFlexMask(7, 1, kv_len, kv_len - 1, 0, None, 0, padding, None)
    with torch.no_grad(), shared_prefix(layout), pytest.raises(ValueError, match="row 2's copy .* holds padding"):
        sink_flex_attention_forward(_Module(4, 2), q, k, v, mask)


def test_layers_with_a_window_grad_and_forced_kernels_do_not_take_it(monkeypatch):
    q, k, v, padding, layout, _, _ = _batch(1)
    kv_len = k.shape[2]
    ran, real = [], attention.flash_shared_prefix
    monkeypatch.setattr(attention, "flash_shared_prefix", lambda *a: ran.append("shared") or real(*a))
    sliding = SinkFlexMask(7, 1, kv_len, kv_len - 1, 0, 8, 0, padding, None)
    full = SinkFlexMask(7, 1, kv_len, kv_len - 1, 0, None, 0, padding, None)
    with shared_prefix(layout):
        with torch.no_grad():
            sink_flex_attention_forward(_Module(4, 2), q, k, v, sliding)  # the window hides most of the span
        sink_flex_attention_forward(_Module(4, 2), q.requires_grad_(), k, v, full)  # training: never the decode path
        monkeypatch.setenv("SINK_FLEX_KERNEL", "blockwise")
        with torch.no_grad():
            sink_flex_attention_forward(_Module(4, 2), q, k, v, full)
    assert ran == []


def test_bad_layouts_are_refused():
    rows = torch.tensor([0, 1])
    with pytest.raises(ValueError, match="bad group"):
        SharedPrefix(((rows, 2, 0, 5),), torch.tensor([5, 5, 0]))  # the source is not a member
    with pytest.raises(ValueError, match="bad group"):
        SharedPrefix(((rows, 0, 0, 5), (torch.tensor([1, 2]), 2, 0, 5)), torch.tensor([5, 5, 5]))  # rows overlap
    with pytest.raises(ValueError, match="own_start"):
        SharedPrefix(((rows, 0, 0, 5),), torch.tensor([4, 5]))  # the source's own keys start inside its span
    q, k, v, padding, layout, _, _ = _batch(1)
    kv_len = k.shape[2]
    mask = SinkFlexMask(6, 1, kv_len, kv_len - 1, 0, None, 0, padding[:6], None)
    with torch.no_grad(), shared_prefix(layout), pytest.raises(ValueError, match="7 rows is active"):
        sink_flex_attention_forward(_Module(4, 2), q[:6], k[:6], v[:6], mask)
