"""sink_flex kernels against the dense fp64 oracle: blockwise (forward + backward), uncompiled flex on CPU (no_grad),
bf16 accuracy against eager-bf16, fully masked rows, dense/BlockMask inputs and bad input."""

import pytest
import torch
from sink_reference import reference_attention, reference_tree_visible, reference_visible
from transformers.models.gpt_oss.modeling_gpt_oss import eager_attention_forward as gpt_oss_eager

from modeling_sinkmoe.sink_flex import SinkFlexMask, blockwise, flex_cuda, sink_flex_attention_forward, sink_rescale

pytestmark = pytest.mark.filterwarnings("ignore:flex_attention called without torch.compile")


D = 16


class _Module(torch.nn.Module):
    """Just what attention functions read from a layer."""

    def __init__(self, heads, kv_heads, sinks=None, **config):
        super().__init__()
        self.num_key_value_groups = heads // kv_heads
        self.sinks = sinks
        self.config = type("Config", (), config)()


def _inputs(b, h, hkv, sq, skv, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(b, h, sq, D, generator=g).to(dtype).requires_grad_()
    k = torch.randn(b, hkv, skv, D, generator=g).to(dtype).requires_grad_()
    v = torch.randn(b, hkv, skv, D, generator=g).to(dtype).requires_grad_()
    sinks = torch.randn(h, generator=g).requires_grad_()
    return q, k, v, sinks


def _padding(b, kv_len, left):
    pad = torch.ones(b, kv_len, dtype=torch.bool)
    if left and b > 1:
        pad[1, :left] = False
    return pad


# (batch, heads, kv_heads, q_len, kv_len, window, prefix, left_pad)
CASES = [
    (1, 4, 4, 300, 300, None, 0, 0),  # full, MHA, 300 = not a multiple of any block
    (2, 4, 2, 300, 300, 37, 0, 0),  # sliding, GQA, batch 2
    (2, 8, 2, 300, 300, 37, 5, 23),  # sliding + prefix + left padding
    (2, 4, 1, 129, 129, None, 0, 70),  # full, MQA, padding spanning block boundaries
    (2, 4, 2, 3, 300, 37, 0, 23),  # decode-like: 3 queries at the end of 300 keys
    (1, 4, 2, 1, 513, None, 0, 0),  # one query, full
]


def _mask_for(b, sq, skv, window, prefix, pad):
    q_offset = skv - sq
    padding = None if pad is None or bool(pad.all()) else pad
    return SinkFlexMask(b, sq, skv, q_offset, 0, window, prefix, padding, None), reference_visible(
        sq, skv, q_offset, 0, window, prefix, pad
    )


def _valid_rows(visible):
    return visible.any(-1, keepdim=True)


def _assert_gradients_match(out, ref, params, seed, rows=1.0, nonzero=False):
    """Gradients of ``sum(out * grad * rows)`` w.r.t. ``params`` (q, k, v[, sinks]) match the reference's within
    1e-5, for one random ``grad``; ``nonzero``: each reference gradient is large enough that a wrong one shows."""
    grad = torch.randn(ref.shape, generator=torch.Generator().manual_seed(seed), dtype=ref.dtype)
    want = torch.autograd.grad((ref * grad * rows).sum(), params)
    got = torch.autograd.grad((out * grad * rows).sum(), params)
    for name, g_got, g_want in zip("qkvs", got, want, strict=False):
        assert not nonzero or g_want.abs().max() > 1e-3, name
        assert (g_got.double() - g_want).abs().max() <= 1e-5, (name, (g_got.double() - g_want).abs().max().item())


@pytest.mark.parametrize("small_blocks", [False, True], ids=["default-blocks", "small-blocks"])
@pytest.mark.parametrize("with_sinks", [True, False], ids=["sinks", "no-sinks"])
@pytest.mark.parametrize("case", CASES, ids=[f"case{i}" for i in range(len(CASES))])
def test_blockwise_matches_reference_fp32(case, with_sinks, small_blocks, monkeypatch):
    if small_blocks:  # many query blocks, several key chunks per row: exercises the online softmax rescaling
        monkeypatch.setattr(blockwise, "Q_BLOCK", 32)
        monkeypatch.setattr(blockwise, "KV_BLOCK", 16)
        monkeypatch.setattr(blockwise, "KV_CHUNK", 48)
    b, h, hkv, sq, skv, window, prefix, left = case
    q, k, v, sinks = _inputs(b, h, hkv, sq, skv)
    sinks = sinks if with_sinks else None
    mask, visible = _mask_for(b, sq, skv, window, prefix, _padding(b, skv, left))
    out, lse = blockwise.blockwise_attention(q, k, v, mask, D**-0.5)
    out = sink_rescale(out, lse, sinks)
    ref = reference_attention(q, k, v, visible, sinks)
    rows = _valid_rows(visible)
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-5, rtol=0)
    _assert_gradients_match(out, ref, [t for t in (q, k, v, sinks) if t is not None], 1, rows)


def _flex_cpu(q, k, v, mask, sinks, dtype=None):
    """The CUDA kernel's code (cached tables, mask data, sink as an extra key), uncompiled: CPU, no grad."""
    inputs = flex_cuda.flex_inputs(mask, "cpu", sinks is not None)
    detached = [t.detach() if dtype is None else t.detach().to(dtype) for t in (q, k, v)]
    return flex_cuda.flex_sink_attention(*detached, inputs, D**-0.5, None if sinks is None else sinks.detach())


@pytest.mark.parametrize("with_sinks", [True, False], ids=["sinks", "no-sinks"])
@pytest.mark.parametrize("case", CASES, ids=[f"case{i}" for i in range(len(CASES))])
def test_flex_kernel_uncompiled_cpu_matches_reference(case, with_sinks):
    b, h, hkv, sq, skv, window, prefix, left = case
    q, k, v, sinks = _inputs(b, h, hkv, sq, skv)
    sinks = sinks if with_sinks else None
    mask, visible = _mask_for(b, sq, skv, window, prefix, _padding(b, skv, left))
    with torch.no_grad():
        out = _flex_cpu(q, k, v, mask, sinks)
    rows = _valid_rows(visible)
    torch.testing.assert_close(
        out.double() * rows, reference_attention(q, k, v, visible, sinks) * rows, atol=1e-5, rtol=0
    )


def test_flex_kernel_unrecognized_mask_function_evaluates_it():
    """An and-overlay we do not recognize (here: packed documents) must still be applied exactly, on every tile."""
    b, h, hkv, s = 1, 4, 2, 260
    q, k, v, sinks = _inputs(b, h, hkv, s, s)
    doc = (torch.arange(s) >= 150).long()[None]  # two packed documents

    def same_doc(bi, hi, qi, ki):
        return doc[bi, qi] == doc[bi, ki]

    mask = SinkFlexMask(b, s, s, 0, 0, None, 0, None, same_doc)
    visible = reference_visible(s, s) & (doc[:, None, :, None] == doc[:, None, None, :])
    ref = reference_attention(q, k, v, visible, sinks)
    with torch.no_grad():
        out_flex = _flex_cpu(q, k, v, mask, sinks)
        out_bw = sink_rescale(*blockwise.blockwise_attention(q, k, v, mask, D**-0.5), sinks)
    torch.testing.assert_close(out_flex.double(), ref, atol=1e-5, rtol=0)
    torch.testing.assert_close(out_bw.double(), ref, atol=1e-5, rtol=0)


def test_bf16_error_no_worse_than_eager_bf16():
    """sink_flex-bf16 vs fp64 reference must be at most 1.0x eager-bf16's own error (it keeps tiles and LSE fp32)."""
    b, h, hkv, s, window = 2, 8, 2, 300, 37
    q, k, v, sinks = _inputs(b, h, hkv, s, s, seed=3, dtype=torch.bfloat16)
    sinks = sinks.detach().to(torch.bfloat16)
    pad = _padding(b, s, 11)
    visible = reference_visible(s, s, window=window, padding=pad)
    ref = reference_attention(q, k, v, visible, sinks)
    rows = _valid_rows(visible).transpose(1, 2)  # [B, S, 1, 1]
    ref = ref.transpose(1, 2)

    additive = torch.zeros(visible.shape, dtype=torch.bfloat16).masked_fill(~visible, torch.finfo(torch.bfloat16).min)
    module = _Module(h, hkv, sinks)
    with torch.no_grad():
        eager, _ = gpt_oss_eager(module, q, k, v, additive, scaling=D**-0.5)
        mask = SinkFlexMask(b, s, s, 0, 0, window, 0, pad, None)
        ours, _ = sink_flex_attention_forward(module, q, k, v, mask, scaling=D**-0.5, s_aux=sinks)
    err_eager = ((eager.double() - ref) * rows).abs().max()
    err_ours = ((ours.double() - ref) * rows).abs().max()
    assert ours.dtype == torch.bfloat16
    assert err_ours <= 1.0 * err_eager, (err_ours, err_eager)


def test_fully_masked_rows_give_zeros_and_finite_grads():
    b, h, hkv, s = 2, 4, 2, 40
    q, k, v, sinks = _inputs(b, h, hkv, s, s)
    pad = _padding(b, s, 10)  # queries 0..9 of sequence 1 see only padding
    mask = SinkFlexMask(b, s, s, 0, 0, None, 0, pad, None)
    for with_sinks in (sinks, None):
        out, lse = blockwise.blockwise_attention(q, k, v, mask, D**-0.5)
        out = sink_rescale(out, lse, with_sinks)
        assert torch.isfinite(out).all()
        assert (out[1, :, :10] == 0).all()
        grads = torch.autograd.grad(out.square().sum(), [q, k, v])
        assert all(torch.isfinite(g).all() for g in grads)


@pytest.mark.parametrize("with_sinks", [True, False])
def test_a_batch_with_no_real_token_still_backpropagates(with_sinks):
    """Every key padded: zeros out, and zero gradients through the attention output alone (without sinks this took
    the SDPA path with no rows to run, whose zeros had no autograd node; found by differential fuzzing)."""
    q, k, v, sinks = _inputs(1, 2, 2, 20, 20)
    mask = SinkFlexMask(1, 20, 20, 0, 0, None, 0, torch.zeros(1, 20, dtype=torch.bool), None)
    out, _ = sink_flex_attention_forward(torch.nn.Module(), q, k, v, mask, s_aux=sinks if with_sinks else None)
    assert (out == 0).all()
    grads = torch.autograd.grad(out.sum(), [q, k, v])
    assert all((g == 0).all() for g in grads)

@pytest.mark.parametrize("kind", ["float", "bool"])
def test_dense_tensor_mask_fallback(kind):
    b, h, hkv, s = 2, 4, 2, 70
    q, k, v, sinks = _inputs(b, h, hkv, s, s)
    visible = reference_visible(s, s, window=9, padding=_padding(b, s, 5))
    dense = (
        visible if kind == "bool" else torch.zeros(visible.shape).masked_fill(~visible, torch.finfo(torch.float32).min)
    )
    out, _ = sink_flex_attention_forward(_Module(h, hkv), q, k, v, dense, s_aux=sinks)
    rows = _valid_rows(visible).transpose(1, 2)
    ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-5, rtol=0)


def test_block_mask_input_on_blockwise_kernel():
    b, h, hkv, s = 2, 4, 2, 200
    q, k, v, sinks = _inputs(b, h, hkv, s, s)
    mask, visible = _mask_for(b, s, s, 21, 3, _padding(b, s, 9))
    block_mask = flex_cuda.block_mask(mask, "cpu")
    out, _ = sink_flex_attention_forward(_Module(h, hkv), q, k, v, block_mask, s_aux=sinks)
    rows = _valid_rows(visible).transpose(1, 2)
    ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-5, rtol=0)


def test_no_mask_means_causal_aligned_to_the_end():
    q, k, v, sinks = _inputs(1, 4, 2, 5, 50)
    out, _ = sink_flex_attention_forward(_Module(4, 2), q, k, v, None, s_aux=sinks, sliding_window=7)
    ref = reference_attention(q, k, v, reference_visible(5, 50, q_offset=45, window=7), sinks).transpose(1, 2)
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)


def test_kernel_override_flex_on_cpu(monkeypatch):
    q, k, v, sinks = _inputs(2, 4, 2, 140, 140)
    mask, visible = _mask_for(2, 140, 140, 30, 2, _padding(2, 140, 7))
    rows = _valid_rows(visible).transpose(1, 2)
    ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    calls = []
    monkeypatch.setattr(flex_cuda, "flex_attention", _spy(flex_cuda.flex_attention, calls))
    with torch.no_grad():
        out, _ = sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=sinks)
    assert len(calls) == 1
    assert calls[0][1].shape[1] == 2 and calls[0][2]["enable_gqa"]  # GQA without repeating K/V
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="no backward on CPU"):
        sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=sinks)
    monkeypatch.setenv("SINK_FLEX_KERNEL", "triton")
    with pytest.raises(ValueError, match="unknown kernel 'triton'"):
        sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=sinks)


def _spy(fn, calls):
    def wrapper(*args, **kwargs):
        calls.append((args[0], args[1], kwargs))
        return fn(*args, **kwargs)

    return wrapper


def test_bad_input_errors():
    q, k, v, sinks = _inputs(1, 4, 2, 8, 8)
    module = _Module(4, 2)
    with pytest.raises(ValueError, match="dropout"):
        sink_flex_attention_forward(module, q, k, v, None, dropout=0.1)
    with pytest.raises(ValueError, match="softcap is not supported"):
        sink_flex_attention_forward(module, q, k, v, None, softcap=30.0)
    with pytest.raises(ValueError, match="head_dim mismatch"):
        sink_flex_attention_forward(module, q, k[..., :8], v, None)
    with pytest.raises(TypeError, match="attention_mask must be"):
        sink_flex_attention_forward(module, q, k, v, [[1, 1]])
    with pytest.raises(ValueError, match="unsupported device meta"):
        sink_flex_attention_forward(module, q.to("meta"), k.to("meta"), v.to("meta"), None)
    with pytest.raises(ValueError, match="one sink logit per query head"):
        sink_flex_attention_forward(module, q, k, v, None, s_aux=sinks[:2])
    with pytest.raises(ValueError, match="incompatible shapes"):
        sink_flex_attention_forward(module, q[:, :3], k, v, None)


# Masks that are dense parts beyond plain causal (batch, heads, kv_heads, q_len, kv_len, window, prefix, left padding)
DENSE_PARTS = {
    "prefill after a cache, left padding": (2, 8, 2, 50, 300, None, 0, 23),
    "decode, 3 queries": (2, 4, 2, 3, 300, None, 0, 23),
    "decode, sliding window + visible prefix, left padding": (2, 4, 2, 1, 300, 37, 5, 23),
    "decode, sliding window, MQA": (1, 4, 1, 1, 300, 37, 0, 0),
    "window covering the keys, visible prefix": (2, 4, 2, 300, 300, 400, 3, 9),
    "sliding window over every query (band parts)": (1, 4, 2, 300, 300, 37, 0, 0),
    "sliding window over every query, left padding": (2, 4, 2, 300, 300, 37, 0, 23),
    "sliding window, window longer than a band chunk": (1, 4, 2, 300, 300, 100, 0, 0),
    "prefill after a cache, sliding window, left padding": (2, 8, 2, 50, 300, 37, 0, 23),
}
# one part per row when rows differ; a band, one per chunk of 64 queries (blocks.BAND_CHUNK), once for every row when
# each row's windows hold real keys only (the prefill after a cache)
PART_COUNTS = dict(zip(DENSE_PARTS, [2, 2, 2, 1, 2, 5, 10, 5, 1], strict=True))


@pytest.mark.parametrize("with_sinks", [True, False], ids=["sinks", "no-sinks"])
@pytest.mark.parametrize("case", DENSE_PARTS)
def test_dense_parts_on_the_cpu_flash_kernel_match_the_reference_with_every_gradient(case, with_sinks):
    """Prefill after a cache and decode (with a window, a single query) are dense parts (``blocks.mask_parts``): the
    CPU flash kernel, one call per part, merged by lse; equal to the fp64 reference on every real query, and so are
    the gradients. (Kernel level: the dispatcher sends batched decode to the blockwise kernel, see below.)"""
    from modeling_sinkmoe.sink_flex import blocks, sdpa

    b, h, hkv, sq, skv, window, prefix, left = DENSE_PARTS[case]
    q, k, v, sinks = _inputs(b, h, hkv, sq, skv, seed=11)
    sinks = sinks if with_sinks else None
    mask, visible = _mask_for(b, sq, skv, window, prefix, _padding(b, skv, left))
    parts = blocks.mask_parts(mask)
    assert parts is not None and len(parts) == PART_COUNTS[case]
    scale = 0.8 * D**-0.5
    out = sdpa.flash_parts(q, k, v, parts, scale, sinks)
    rows = _valid_rows(visible)
    ref = reference_attention(q, k, v, visible, sinks, scale=scale)
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-5, rtol=0)
    _assert_gradients_match(out, ref, [t for t in (q, k, v, sinks) if t is not None], 2, rows, nonzero=True)
    with torch.no_grad():  # the no-grad path (decode, logprob passes) is the same computation without autograd
        torch.testing.assert_close(sdpa.flash_parts(q, k, v, parts, scale, sinks), out.detach(), atol=0, rtol=0)


@pytest.mark.parametrize("with_sinks", [True, False], ids=["sinks", "no-sinks"])
def test_batched_decode_of_a_sliding_layer_is_one_flash_call_over_the_shared_window(with_sinks, monkeypatch):
    """Left-padded rows whose windows hold no padding see the same last keys: one flash call for all of them, equal
    to the fp64 reference."""
    from modeling_sinkmoe.sink_flex import attention

    b, h, hkv, skv, window = 3, 4, 2, 300, 37
    q, k, v, sinks = _inputs(b, h, hkv, 1, skv, seed=13)
    sinks = sinks if with_sinks else None
    padding = torch.ones(b, skv, dtype=torch.bool)
    padding[1, :40], padding[2, :250] = False, False
    mask, visible = _mask_for(b, 1, skv, window, 0, padding)
    calls, real = [], attention.flash_parts
    monkeypatch.setattr(attention, "blockwise_attention", None)  # must not run
    monkeypatch.setattr(attention, "flash_parts", lambda *a: calls.append(a[3]) or real(*a))
    with torch.no_grad():
        out, _ = sink_flex_attention_forward(_Module(h, hkv), q, k, v, mask, scaling=0.3, s_aux=sinks)
    assert calls == [[(slice(None), 0, 1, [(skv - window, skv, False)])]]
    ref = reference_attention(q, k, v, visible, sinks, scale=0.3).transpose(1, 2)
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)


def test_a_short_sliding_row_without_sinks_keeps_its_window():
    """A row shorter than a band chunk is one band part over its own keys, which looks like plain causal attention
    but is not: it must not reach SDPA's ``is_causal`` (that would drop the window)."""
    q, k, v, _ = _inputs(1, 4, 2, 50, 50, seed=5)
    mask, visible = _mask_for(1, 50, 50, 20, 0, None)
    out, _ = sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, scaling=0.3)
    ref = reference_attention(q, k, v, visible, None, scale=0.3).transpose(1, 2)
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)


# name: (prefix, padded key ranges per row, the kernel that must run); 3 rows, 300 keys, window 37, one query
BATCHED_SLIDING_DECODE = {
    "holes before every window": (0, {0: [(100, 110)], 1: [(0, 40), (200, 230)], 2: [(0, 250)]}, "flash parts"),
    "visible prefix real in every row, holes between": (5, {0: [(50, 60)], 1: [(100, 250)]}, "flash parts"),
    "padding inside one row's window": (0, {1: [(280, 281)]}, "blockwise"),
    "padding inside one row's visible prefix": (5, {2: [(0, 3)]}, "blockwise"),
}


@pytest.mark.parametrize("case", BATCHED_SLIDING_DECODE)
def test_batched_sliding_decode_takes_one_flash_call_only_when_every_row_sees_the_same_keys(case, monkeypatch):
    """The shortcut that reads only the window's (and prefix's) padding: holes elsewhere do not matter, padding that
    a row would see does (then each row's own keys decide). Every case equals the fp64 reference."""
    from modeling_sinkmoe.sink_flex import attention

    prefix, holes, expected = BATCHED_SLIDING_DECODE[case]
    b, h, hkv, skv, window = 3, 4, 2, 300, 37
    q, k, v, sinks = _inputs(b, h, hkv, 1, skv, seed=17)
    padding = torch.ones(b, skv, dtype=torch.bool)
    for row, spans in holes.items():
        for start, end in spans:
            padding[row, start:end] = False
    mask, visible = _mask_for(b, 1, skv, window, prefix, padding)
    ran = []
    for name in ("blockwise_attention", "flash_parts"):
        real = getattr(attention, name)
        monkeypatch.setattr(attention, name, lambda *a, _n=name, _f=real, **kw: ran.append(_n) or _f(*a, **kw))
    with torch.no_grad():
        out, _ = sink_flex_attention_forward(_Module(h, hkv), q, k, v, mask, scaling=0.3, s_aux=sinks)
    assert ran == [{"flash parts": "flash_parts", "blockwise": "blockwise_attention"}[expected]]
    ref = reference_attention(q, k, v, visible, sinks, scale=0.3).transpose(1, 2)
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)


def test_masks_that_are_not_dense_parts():
    """A band with a visible prefix, an unrecognized mask function and a hole in the padding are not dense parts."""
    from modeling_sinkmoe.sink_flex import blocks

    assert blocks.mask_parts(_mask_for(1, 300, 300, 37, 4, None)[0]) is None
    assert blocks.mask_parts(_mask_for(1, 3, 300, 37, 4, None)[0]) is None
    holes = torch.ones(1, 300, dtype=torch.bool)
    holes[0, 100] = False
    assert blocks.mask_parts(SinkFlexMask(1, 300, 300, 0, 0, None, 0, holes, None)) is None
    custom = SinkFlexMask(1, 300, 300, 0, 0, None, 0, None, lambda b, h, q, kv: kv <= q)
    assert blocks.mask_parts(custom) is None


# Plain causal masks (one row's real tokens contiguous, no window shorter than the row): (batch, heads, kv_heads,
# length, left padding of row 1).
PLAIN_CAUSAL = [(1, 4, 4, 300, 0), (2, 4, 2, 300, 0), (2, 8, 2, 129, 70), (2, 4, 1, 257, 3)]


@pytest.mark.parametrize("case", PLAIN_CAUSAL, ids=["mha", "gqa", "gqa-left-pad", "mqa-left-pad"])
def test_sinks_on_the_cpu_flash_kernel_match_the_reference_with_every_gradient(case, monkeypatch):
    """Plain causal with sinks, fp32, CPU: the flash kernel plus the lse rescale (not blockwise), equal to the fp64
    reference on every real query, and so are the q, k, v and sink gradients."""
    from modeling_sinkmoe.sink_flex import attention

    b, h, hkv, s, left = case
    q, k, v, sinks = _inputs(b, h, hkv, s, s, seed=5)
    mask, visible = _mask_for(b, s, s, None, 0, _padding(b, s, left))
    flash = []
    monkeypatch.setattr(attention, "blockwise_attention", None)  # must not run
    real = attention.flash_parts
    monkeypatch.setattr(attention, "flash_parts", lambda *a: flash.append(len(a[3])) or real(*a))
    scale = 0.7 * D**-0.5  # not the default: a kernel that ignored it would show
    out, _ = sink_flex_attention_forward(_Module(h, hkv), q, k, v, mask, scaling=scale, s_aux=sinks)
    assert flash == [1 if not left else b]  # one part, or one per row over its real tokens
    rows = _valid_rows(visible).transpose(1, 2)
    ref = reference_attention(q, k, v, visible, sinks, scale=scale).transpose(1, 2)
    if left:  # queries on padding are not attended from; their output is not used
        rows = rows & _padding(b, s, left)[:, :, None, None]
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-5, rtol=0)
    _assert_gradients_match(out, ref, (q, k, v, sinks), 2, rows, nonzero=True)


# name: (SinkFlexMask arguments beyond length 300: window, prefix, left padding of row 1, queries, batch), sinks,
# dtype, the kernel that runs on CPU with kernel choice "auto".
KERNEL_CHOICE = {
    "causal, sinks": ((None, 0, 0, 300, 2), True, torch.float32, "flash parts"),
    "causal, no sinks": ((None, 0, 0, 300, 2), False, torch.float32, "sdpa"),
    "left padding, sinks": ((None, 0, 9, 300, 2), True, torch.float32, "flash parts"),
    "window covering the row, sinks": ((300, 0, 0, 300, 2), True, torch.float32, "flash parts"),
    "sliding window, sinks": ((37, 0, 0, 300, 2), True, torch.float32, "flash parts"),
    "sliding window, no sinks": ((37, 0, 0, 300, 2), False, torch.float32, "flash parts"),
    "sliding window, left padding, sinks": ((37, 0, 9, 300, 2), True, torch.float32, "flash parts"),
    "sliding window + visible prefix, sinks": ((37, 4, 0, 300, 2), True, torch.float32, "blockwise"),
    "prefill after a cache (50 queries), left padding, sinks": ((None, 0, 9, 50, 2), True, torch.float32,
                                                                "flash parts"),
    "decode (3 queries), batch 1, sinks": ((None, 0, 0, 3, 1), True, torch.float32, "flash parts"),
    "decode (3 queries), batch 1, no sinks": ((None, 0, 0, 3, 1), False, torch.float32, "flash parts"),
    "decode (1 query), batch 1, sliding window + visible prefix, sinks": ((37, 4, 0, 1, 1), True, torch.float32,
                                                                          "flash parts"),
    "decode (3 queries), batch 1, sliding window, sinks": ((37, 0, 0, 3, 1), True, torch.float32, "flash parts"),
    "decode (3 queries), batch 1, sliding window + visible prefix, sinks": ((37, 4, 0, 3, 1), True, torch.float32,
                                                                           "blockwise"),
    "decode (1 query), batch 2, left padding, sinks": ((None, 0, 9, 1, 2), True, torch.float32, "blockwise"),
    "decode (1 query), batch 2, sliding window past the padding, sinks": ((37, 0, 9, 1, 2), True, torch.float32,
                                                                          "flash parts"),
    "decode (1 query), batch 2, sliding window into the padding, sinks": ((37, 0, 280, 1, 2), True, torch.float32,
                                                                          "blockwise"),
    "causal, sinks, bf16": ((None, 0, 0, 300, 2), True, torch.bfloat16, "blockwise"),
}


@pytest.mark.parametrize("kind", KERNEL_CHOICE)
def test_which_kernel_each_mask_kind_takes_on_cpu(kind, monkeypatch):
    from modeling_sinkmoe.sink_flex import attention

    (window, prefix, left, queries, batch), with_sinks, dtype, expected = KERNEL_CHOICE[kind]
    ran = []

    def spy(name, fn):
        return lambda *a, **kw: ran.append(name) or fn(*a, **kw)

    monkeypatch.setattr(attention, "blockwise_attention", spy("blockwise", attention.blockwise_attention))
    monkeypatch.setattr(attention, "flash_parts", spy("flash parts", attention.flash_parts))
    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention",
                        spy("sdpa", torch.nn.functional.scaled_dot_product_attention))
    q, k, v, sinks = _inputs(batch, 4, 2, queries, 300, dtype=dtype)
    mask, _ = _mask_for(batch, queries, 300, window, prefix, _padding(batch, 300, left))
    with torch.no_grad() if queries <= 16 else torch.enable_grad():
        sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=sinks.to(dtype) if with_sinks else None)
    assert set(ran) == {expected}, ran
    monkeypatch.setenv("SINK_FLEX_KERNEL", "blockwise")  # a forced kernel runs as forced
    ran.clear()
    with torch.no_grad():
        sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=sinks.to(dtype) if with_sinks else None)
    assert ran == ["blockwise"]


def _tree_row(root=70, mid=40):
    """A row as the GRPO packer lays it out: a three-level prefix tree (an episode that ends where another goes on,
    two that part later) and a separate document. Returns (position, reach, paths)."""
    from trainer.packing import make_units

    g = torch.Generator().manual_seed(3)
    ids = lambda n: torch.randint(0, 50, (n,), generator=g)  # noqa: E731
    shared, middle = ids(root), ids(mid)
    seqs = [torch.cat([shared, middle, ids(30)]), torch.cat([shared, middle, ids(55)]), torch.cat([shared, ids(45)]),
            torch.cat([shared, middle]), 100 + ids(50)]
    units, _ = make_units(seqs, share=True)
    offsets = [0, len(units[0])]
    paths = {m: u.paths[m] + o for u, o in zip(units, offsets, strict=True) for m in u.members}
    position = torch.cat([u.position for u in units])
    reach = torch.cat([u.reach + o for u, o in zip(units, offsets, strict=True)])
    return position, reach, paths


@pytest.mark.parametrize("window", [None, 9, 40, 100], ids=lambda w: f"window-{w}")
@pytest.mark.parametrize("with_sinks", [True, False], ids=["sinks", "no-sinks"])
def test_prefix_tree_on_the_cpu_flash_kernel_matches_the_reference_with_every_gradient(with_sinks, window,
                                                                                       monkeypatch):
    """A packed prefix-tree row runs as dense parts on the CPU flash kernel, merged by lse: without a window (a
    full-attention layer of the GRPO update) and with one (a sliding layer: band parts, windows shorter than a node,
    reaching across nodes, and longer than a band chunk). Equal to the fp64 reference built from the sequences'
    paths, and so are the q, k, v and sink gradients."""
    from modeling_sinkmoe.sink_flex import attention, prefix_tree_block_mask

    position, reach, paths = _tree_row()
    length = position.shape[0]
    mask = prefix_tree_block_mask(position, reach, window, 0)
    parts = []
    monkeypatch.setattr(attention, "blockwise_attention", None)  # must not run
    real = attention.flash_parts
    monkeypatch.setattr(attention, "flash_parts", lambda *a: parts.append(a[3]) or real(*a))
    q, k, v, sinks = _inputs(1, 8, 2, length, length, seed=7)
    sinks = sinks if with_sinks else None
    scale = 0.6 * D**-0.5
    out, _ = sink_flex_attention_forward(_Module(8, 2), q, k, v, mask, scaling=scale, s_aux=sinks)
    # root, the middle node, its two leaves, the ended episode's sibling branch, the separate document
    assert len(parts) == 1 and sum(len(spans) for *_, spans in parts[0]) > len(parts[0]) >= 5
    visible = reference_tree_visible(length, position, paths, window)[None, None]
    ref = reference_attention(q, k, v, visible, sinks, scale=scale).transpose(1, 2)
    torch.testing.assert_close(out.double(), ref, atol=1e-5, rtol=0)
    _assert_gradients_match(out, ref, [t for t in (q, k, v, sinks) if t is not None], 4, nonzero=True)


# name: (window, prefix), sinks, dtype, the kernel a packed prefix-tree row takes on CPU with kernel choice "auto"
TREE_KERNEL_CHOICE = {
    "full layer, sinks": ((None, 0), True, torch.float32, "flash parts"),
    "full layer, no sinks": ((None, 0), False, torch.float32, "flash parts"),
    "window longer than every path, sinks": ((1000, 4), True, torch.float32, "flash parts"),
    "sliding window, sinks": ((9, 0), True, torch.float32, "flash parts"),
    "sliding window, no sinks": ((9, 0), False, torch.float32, "flash parts"),
    "sliding window + visible prefix, no sinks": ((9, 4), False, torch.float32, "blockwise"),
    "full layer, sinks, bf16": ((None, 0), True, torch.bfloat16, "blockwise"),
}


@pytest.mark.parametrize("kind", TREE_KERNEL_CHOICE)
def test_which_kernel_a_prefix_tree_row_takes_on_cpu(kind, monkeypatch):
    from modeling_sinkmoe.sink_flex import attention, prefix_tree_block_mask

    (window, prefix), with_sinks, dtype, expected = TREE_KERNEL_CHOICE[kind]
    position, reach, paths = _tree_row(root=20, mid=10)
    length = position.shape[0]
    ran, real = [], attention.flash_parts
    monkeypatch.setattr(attention, "blockwise_attention",
                        lambda *a, **kw: ran.append("blockwise") or blockwise.blockwise_attention(*a, **kw))
    monkeypatch.setattr(attention, "flash_parts", lambda *a: ran.append("flash parts") or real(*a))
    q, k, v, sinks = _inputs(1, 4, 2, length, length, dtype=dtype)
    mask = prefix_tree_block_mask(position, reach, window, prefix)
    s_aux = sinks.to(dtype) if with_sinks else None
    out, _ = sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=s_aux)
    assert ran == [expected]
    visible = reference_tree_visible(length, position, paths, window, prefix)[None, None]
    ref = reference_attention(q, k, v, visible, s_aux).transpose(1, 2)
    assert (out.double() - ref).abs().max() < (1e-5 if dtype == torch.float32 else 5e-2)
    monkeypatch.setenv("SINK_FLEX_KERNEL", "blockwise")  # a forced kernel runs as forced
    ran.clear()
    sink_flex_attention_forward(_Module(4, 2), q, k, v, mask, s_aux=s_aux)
    assert ran == ["blockwise"]
