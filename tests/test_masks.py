"""Mask semantics of sink_flex on CPU: mask_mod closures, transformers-pattern recognition, the analytic block
structure, BlockMask construction/caching, the blockwise plan's sparsity, and the registered mask function."""

import itertools

import pytest
import torch
from sink_reference import reference_attention, reference_tree_visible, reference_visible
from torch.nn.attention.flex_attention import _ordered_to_dense
from transformers import GptOssConfig, masking_utils
from transformers.masking_utils import create_causal_mask, create_sliding_window_causal_mask

import modeling_sinkmoe  # noqa: F401  (registers sink_flex)
from modeling_sinkmoe.sink_flex import SinkFlexMask, VisiblePrefix, blocks, blockwise, flex_cuda, sink_flex_mask
from modeling_sinkmoe.sink_flex.blocks import block_structure
from modeling_sinkmoe.sink_flex.masks import all_true, is_standard_mask_function, structure_mask


def _grid(q_len, kv_len, b=1):
    return (
        torch.arange(b)[:, None, None],
        torch.zeros((), dtype=torch.long),
        torch.arange(q_len)[None, :, None],
        torch.arange(kv_len)[None, None, :],
    )


def _evaluate(mask_mod, q_len, kv_len, b=1):
    return torch.broadcast_to(mask_mod(*_grid(q_len, kv_len, b)), (b, q_len, kv_len))


@pytest.mark.parametrize("window,prefix", [(None, 0), (5, 0), (5, 3), (1, 0), (64, 10)])
def test_structure_mask_matches_eager_convention(window, prefix):
    got = _evaluate(structure_mask(window, prefix), 40, 40)
    assert torch.equal(got, reference_visible(40, 40, window=window, prefix=prefix)[:, 0])
    if window is not None and prefix == 0:  # transformers' own sliding causal mask function, same indices
        hf = masking_utils.sliding_window_causal_mask_function(window)
        assert torch.equal(got, _evaluate(hf, 40, 40))


def test_sink_flex_mask_mod_offsets_and_padding():
    pad = torch.ones(2, 30, dtype=torch.bool)
    pad[1, :7] = False
    mask = SinkFlexMask(2, 4, 30, 26, 0, 9, 2, pad, None)
    assert torch.equal(_evaluate(mask.mask_mod, 4, 30, b=2), reference_visible(4, 30, 26, 0, 9, 2, pad)[:, 0])
    # offsets on both sides (a sliding cache whose first kept key is absolute position 10)
    mask = SinkFlexMask(1, 3, 12, 19, 10, 8, 0, None, None)
    assert torch.equal(_evaluate(mask.mask_mod, 3, 12), reference_visible(3, 12, 19, 10, 8)[:, 0])


def test_standard_mask_functions_are_recognized_and_nothing_else():
    assert is_standard_mask_function(masking_utils.causal_mask_function, sliding=False, prefix=0)
    sliding = masking_utils.sliding_window_causal_mask_function(7)
    assert is_standard_mask_function(sliding, sliding=True, prefix=0)
    with_prefix = masking_utils.or_masks(sliding, VisiblePrefix(3))
    assert is_standard_mask_function(with_prefix, sliding=True, prefix=3)
    # the prefix is data from the config: an overlay that disagrees with it, or a missing one, is not standard
    assert not is_standard_mask_function(with_prefix, sliding=True, prefix=4)
    assert not is_standard_mask_function(with_prefix, sliding=True, prefix=0)
    assert not is_standard_mask_function(sliding, sliding=True, prefix=3)
    assert not is_standard_mask_function(sliding, sliding=False, prefix=0)
    # anything else is not analytic: the exact function will be evaluated on every tile
    assert not is_standard_mask_function(masking_utils.or_masks(sliding, lambda b, h, q, kv: kv < 3), True, 3)
    assert not is_standard_mask_function(masking_utils.and_masks(sliding, lambda b, h, q, kv: kv >= 0), True, 0)
    assert not is_standard_mask_function(masking_utils.bidirectional_mask_function, sliding=False, prefix=0)
    assert not is_standard_mask_function(lambda b, h, q, kv: kv <= q, sliding=False, prefix=0)


PARAMS = list(
    itertools.product(
        [(37, 37, 0, 0), (1, 50, 49, 0), (5, 20, 40, 25), (64, 64, 0, 0)],  # q_len, kv_len, q_offset, kv_offset
        [None, 1, 6, 17],  # window
        [0, 4],  # prefix
        [(8, 8), (16, 4), (5, 7)],  # q_block, kv_block
    )
)


@pytest.mark.parametrize("shape,window,prefix,block_sizes", PARAMS)
def test_block_structure_is_exact_superset_and_full_subset(shape, window, prefix, block_sizes):
    q_len, kv_len, q_off, kv_off = shape
    bq, bk = block_sizes
    dense = reference_visible(q_len, kv_len, q_off, kv_off, window, prefix)[0, 0]
    any_vis, all_vis = block_structure(q_len, kv_len, q_off, kv_off, window, prefix, bq, bk)
    for i, j in itertools.product(range(any_vis.shape[0]), range(any_vis.shape[1])):
        tile = dense[i * bq : (i + 1) * bq, j * bk : (j + 1) * bk]
        assert bool(any_vis[i, j]) == bool(tile.any()), (i, j)  # exact for causal AND (window OR prefix)
        if all_vis[i, j]:
            assert tile.all(), (i, j)
    if window is None or prefix == 0:  # no union of two patterns: "fully visible" is exact as well
        assert all(
            bool(all_vis[i, j]) == bool(dense[i * bq : (i + 1) * bq, j * bk : (j + 1) * bk].all())
            for i, j in itertools.product(range(all_vis.shape[0]), range(all_vis.shape[1]))
        )


@pytest.mark.parametrize("padded", [False, True])
@pytest.mark.parametrize("window,prefix", [(None, 0), (40, 0), (40, 130)])
def test_analytic_block_mask_on_cpu(window, prefix, padded):
    b, s = 2, 300
    pad = torch.ones(b, s, dtype=torch.bool)
    if padded:
        pad[1, :150] = False  # all of block 0 and part of block 1 padded for sequence 1
    mask = SinkFlexMask(b, s, s, 0, 0, window, prefix, pad if padded else None, None)
    block_mask = flex_cuda.block_mask(mask, "cpu")
    dense = reference_visible(s, s, window=window, prefix=prefix, padding=pad)[:, 0]  # [B, S, S]
    assert block_mask.kv_num_blocks.shape[:2] == (1, 1)  # B = H = 1 always: padding is data for the mask_mod
    assert torch.equal(_evaluate(block_mask.mask_mod, s, s, b), dense)  # the exact mask_mod
    visited = block_mask.to_dense()[0, 0]
    full_idx = block_mask.full_kv_indices
    full = _ordered_to_dense(block_mask.full_kv_num_blocks, full_idx, full_idx.shape[-1])[0, 0]
    n = visited.shape[-1]
    for i, j in itertools.product(range(n), range(n)):
        tile = dense[:, i * 128 : (i + 1) * 128, j * 128 : (j + 1) * 128]
        if not visited[i, j]:
            assert not tile.any(), (i, j)  # every visible pair is in a listed tile
        if full[i, j]:
            assert tile.all() and tile.shape[-1] == 128 and not padded, (i, j)  # full tiles skip the mask_mod


def test_block_tables_cache():
    flex_cuda.TABLES.clear()
    tables = lambda m: flex_cuda.TABLES.get(m, "cpu", sink=True, block=flex_cuda.FLEX_BLOCK)  # noqa: E731
    first = tables(SinkFlexMask(1, 256, 256, 0, 0, 128, 0, None, None))
    again = tables(SinkFlexMask(3, 256, 256, 0, 0, 128, 0, None, None))  # next step / batch
    other = tables(SinkFlexMask(1, 256, 256, 0, 0, None, 0, None, None))  # full layer
    assert first is again and first is not other
    pad = torch.ones(2, 256, dtype=torch.bool)
    pad[0, :3] = False
    padded = tables(SinkFlexMask(2, 256, 256, 0, 0, 128, 0, pad, None))
    pad2 = torch.ones(2, 256, dtype=torch.bool)
    pad2[1, 200:] = False
    assert tables(SinkFlexMask(2, 256, 256, 0, 0, 128, 0, pad2, None)) is padded  # next padded batch: no rebuild
    assert padded is not first and len(flex_cuda.TABLES) == 3


def _visited_pairs(mask):
    plan = blocks.plan_for(mask, blockwise.Q_BLOCK, blockwise.KV_BLOCK, blockwise.KV_CHUNK)
    return sum((q1 - q0) * (k1 - k0) for q0, q1, chunks in plan for k0, k1, _ in chunks), plan


def test_plan_covers_mask_and_sliding_cost_is_linear():
    s, w = 1000, 50
    pad = torch.ones(2, s, dtype=torch.bool)
    pad[1, :300] = False
    pad[0, :260] = False
    mask = SinkFlexMask(2, s, s, 0, 0, w, 7, pad, None)
    _, plan = _visited_pairs(mask)
    covered = torch.zeros(s, s, dtype=torch.bool)
    for q0, q1, chunks in plan:
        for k0, k1, _ in chunks:
            covered[q0:q1, k0:k1] = True
    dense = reference_visible(s, s, window=w, prefix=7, padding=pad)[:, 0].any(0)
    assert not (dense & ~covered).any()  # every visible pair is visited
    assert not covered[:, :256].any()  # keys 0..255 are padding in both sequences: their blocks are skipped

    sliding = [_visited_pairs(SinkFlexMask(1, n, n, 0, 0, 128, 0, None, None))[0] for n in (4096, 8192, 16384)]
    assert sliding[1] == pytest.approx(2 * sliding[0], rel=0.05) and sliding[2] == pytest.approx(
        4 * sliding[0], rel=0.05
    )
    assert sliding[2] < 0.05 * 16384**2  # O(S*w), not O(S^2)


def _cfg(**kw):
    cfg = GptOssConfig(
        vocab_size=32,
        hidden_size=16,
        intermediate_size=16,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=8,
        num_local_experts=2,
        num_experts_per_tok=1,
        sliding_window=6,
        layer_types=["sliding_attention", "full_attention"],
        **kw,
    )
    cfg._attn_implementation = "sink_flex"
    return cfg


def test_registered_mask_function_through_transformers_builders():
    cfg = _cfg()
    embeds = torch.zeros(2, 20, 16)
    pad2d = torch.ones(2, 20, dtype=torch.long)
    pad2d[0, :4] = 0
    full = create_causal_mask(config=cfg, inputs_embeds=embeds, attention_mask=pad2d, cache=None)
    sliding = create_sliding_window_causal_mask(config=cfg, inputs_embeds=embeds, attention_mask=pad2d, cache=None)
    assert isinstance(full, SinkFlexMask) and isinstance(sliding, SinkFlexMask)
    assert (full.window, sliding.window) == (None, 6) and full.analytic and sliding.analytic
    padding = pad2d.bool()
    assert torch.equal(_evaluate(full.mask_mod, 20, 20, 2), reference_visible(20, 20, padding=padding)[:, 0])
    assert torch.equal(
        _evaluate(sliding.mask_mod, 20, 20, 2), reference_visible(20, 20, window=6, padding=padding)[:, 0]
    )
    no_pad = create_causal_mask(config=cfg, inputs_embeds=embeds, attention_mask=torch.ones(2, 20), cache=None)
    assert no_pad.padding is None  # all-ones padding adds nothing (keeps the BlockMask broadcast over batch)

    # an overlay we do not recognize (SinkMoe-style prefix lambda): kept and evaluated exactly, prefix from config
    cfg_p = _cfg()
    cfg_p.visible_prefix_length = 3
    overlay = lambda b, h, q, kv: (kv < 3) & (kv <= q)  # noqa: E731
    with_prefix = create_sliding_window_causal_mask(
        config=cfg_p, inputs_embeds=embeds, attention_mask=None, cache=None, or_mask_function=overlay
    )
    # unrecognized + prefix: where the prefix lies is unknown (packed documents each have one): causal bound only
    assert not with_prefix.analytic and (with_prefix.window, with_prefix.prefix) == (None, 0)
    assert torch.equal(_evaluate(with_prefix.mask_mod, 20, 20), reference_visible(20, 20, window=6, prefix=3)[:, 0])


def test_registered_mask_function_refuses_bidirectional():
    with pytest.raises(ValueError, match="only causal"):
        sink_flex_mask(1, 4, 4, mask_function=masking_utils.bidirectional_mask_function, config=_cfg())


def test_sinkmoe_sliding_mask_is_recognized_as_window_plus_prefix():
    """SinkMoe builds its sliding masks with a VisiblePrefix overlay, so sink_flex gets them as analytic masks."""
    from modeling_sinkmoe import SinkMoeConfig, SinkMoeForCausalLM

    config = SinkMoeConfig(vocab_size=32, hidden_size=16, intermediate_size=16, num_hidden_layers=2,
                           num_attention_heads=2, num_key_value_heads=1, sliding_window=6, visible_prefix_length=4)
    model = SinkMoeForCausalLM(config).model
    model.set_attn_implementation("sink_flex")
    embeds = torch.zeros(1, 30, 16)
    masks = model.layer_masks(embeds, None, None, torch.arange(30)[None])
    sliding = masks["sliding_attention"]
    assert sliding.analytic and (sliding.window, sliding.prefix) == (6, 4)
    assert torch.equal(_evaluate(VisiblePrefix(4), 30, 30) | _evaluate(
        masking_utils.sliding_window_causal_mask_function(6), 30, 30), reference_visible(30, 30, window=6, prefix=4)[:, 0])


@pytest.mark.parametrize("shape,window,prefix,block_sizes", PARAMS[::3])
def test_blockwise_plan_emits_exactly_the_block_structure(shape, window, prefix, block_sizes):
    """The blockwise kernel's plan visits exactly the structure's tiles, and marks full exactly its full ones (the
    structure itself is checked against the dense oracle above)."""
    q_len, kv_len, q_off, kv_off = shape
    bq, bk = block_sizes
    mask = SinkFlexMask(1, q_len, kv_len, q_off, kv_off, window, prefix, None, None)
    any_vis, all_vis = block_structure(q_len, kv_len, q_off, kv_off, window, prefix, bq, bk)
    plan = blocks.plan_for(mask, bq, bk, 10**9)
    assert len(plan) == any_vis.shape[0]
    for i, (_, _, chunks) in enumerate(plan):
        visited = torch.zeros(any_vis.shape[1], dtype=torch.bool)
        full = torch.zeros_like(visited)
        for k0, k1, is_full in chunks:
            visited[k0 // bk : -(-k1 // bk)] = True
            full[k0 // bk : -(-k1 // bk)] = is_full
        assert torch.equal(visited, any_vis[i]) and torch.equal(full, all_vis[i]), i


def _tree_row():
    """A prefix-tree row (trainer.packing's layout) of 5 token sequences: 3 share 9 tokens, two of those share 17;
    one is a prefix of another; one shares nothing. Returns the row's (position, reach) and each sequence's path
    (row index of each of its tokens)."""
    from trainer.packing import make_units

    g = torch.Generator().manual_seed(0)
    ids = lambda n: torch.randint(0, 50, (n,), generator=g)  # noqa: E731
    root, mid = ids(9), ids(8)
    seqs = [torch.cat([root, mid, ids(6)]), torch.cat([root, mid, ids(11)]), torch.cat([root, ids(7)]),
            torch.cat([root, mid]), 100 + ids(13)]
    units, _ = make_units(seqs, share=True)
    assert [len(u.members) for u in units] == [4, 1]
    offsets = [0, len(units[0])]
    paths = {m: u.paths[m] + o for u, o in zip(units, offsets, strict=True) for m in u.members}
    position = torch.cat([u.position for u in units])
    reach = torch.cat([u.reach + o for u, o in zip(units, offsets, strict=True)])
    return position, reach, paths


@pytest.mark.parametrize("window,prefix,block", [(None, 0, 4), (5, 0, 4), (5, 3, 4), (6, 2, 8), (None, 0, 128)])
def test_prefix_tree_mask_and_blocks_follow_each_sequence(window, prefix, block):
    from modeling_sinkmoe.sink_flex import prefix_tree_block_mask

    position, reach, paths = _tree_row()
    length = position.shape[0]
    want = reference_tree_visible(length, position, paths, window, prefix)
    mask = prefix_tree_block_mask(position, reach, window, prefix, block)
    assert torch.equal(_evaluate(mask.mask_mod, length, length)[0], want)
    assert mask.shape == (1, 1, length, length)
    n = -(-length // block)
    padded = torch.nn.functional.pad(want, (0, n * block - length, 0, n * block - length))
    tiles = padded.view(n, block, n, block).transpose(1, 2)
    in_range = torch.nn.functional.pad(torch.ones(length, length, dtype=torch.bool),
                                       (0, n * block - length, 0, n * block - length)).view(n, block, n, block)
    any_pair = tiles.flatten(2).any(-1)
    all_pairs = (tiles | ~in_range.transpose(1, 2)).flatten(2).all(-1) & any_pair
    visited = mask.to_dense()[0, 0].bool()
    full = _ordered_to_dense(mask.full_kv_num_blocks, mask.full_kv_indices, n)[0, 0].bool()
    assert torch.equal(visited & any_pair, any_pair)  # every tile with a visible pair is visited
    assert not (full & ~all_pairs).any()  # a tile marked full is fully visible
    if window is not None and block == 4:
        assert visited.sum() < (torch.ones(n, n).tril() > 0).sum()  # the window and the documents skip tiles
    q, k, v = (torch.randn(1, h, length, 8, generator=torch.Generator().manual_seed(h)) for h in (4, 2, 2))
    out, _ = blockwise.blockwise_attention(q, k, v, mask, 8**-0.5)
    assert (out.double() - reference_attention(q, k, v, want[None, None])).abs().max() < 1e-5


def test_all_true_is_torch_all_on_bool_masks():
    g = torch.Generator().manual_seed(0)
    padding = torch.rand(16, 300, generator=g) > 0.01
    for mask in (padding, torch.ones(16, 300, dtype=torch.bool), padding[:, 250:], padding.T, padding[:0],
                 torch.ones(3, 5, dtype=torch.bool).index_fill_(1, torch.tensor([4]), False)[:, 1:]):
        assert all_true(mask) == bool(mask.all()), mask.shape
