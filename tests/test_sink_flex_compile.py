"""The compiled flex region on CPU, with the CUDA path's compile front end: graph count over an RL call sequence,
the hard failure instead of a dense fallback, cached tables for padded batches, tile kinds, one q/k/v dtype, and the
sink-as-key arithmetic (forward and backward) against the fp64 oracle.

Emulation: ``attention.compiles_flex`` is made to say "compile" on CPU, the region is compiled with dynamo's
counting backend over ``aot_eager`` (same front end, guards and recompile decisions as Inductor, and AOTAutograd's
tracing as Inductor uses it, which also matters under activation checkpointing; the graph then runs eagerly) and
PyTorch's CPU-only refusal of flex backward (``_validate_device``) is lifted, so training steps run through flex too.
What this cannot see: guards Inductor adds while lowering (``q_len < 128``); each call records that flag so the
``cuda`` test can bound Inductor's graph count by the emulated one split by it.
"""

import itertools
import warnings

import pytest
import torch
import torch.nn.attention.flex_attention as torch_flex
from sink_reference import reference_attention, reference_visible
from test_sink_flex_models import _batch, _pair
from torch._dynamo.testing import CompileCounterWithBackend
from torch.nn.attention.flex_attention import create_block_mask
from transformers import DynamicCache

from modeling_sinkmoe.sink_flex import SinkFlexMask, attention, flex_cuda
from modeling_sinkmoe.sink_flex.masks import data_mask

UNCOMPILED = "flex_attention called without torch.compile"


def emulate(monkeypatch, backend="aot_eager"):
    """The CUDA kernel selection and compile path on CPU; returns (counter, keys of the compiled calls). A key is
    the code's own :class:`flex_cuda.GraphKey` of the call plus, last, Inductor's ``q_len < 128``
    (:func:`flex_cuda.inductor_split`, not a dynamo guard: the emulated graphs are the distinct keys without it)."""
    torch._dynamo.reset()
    flex_cuda.compiled.cache_clear()
    counter, keys = CompileCounterWithBackend(backend), []
    monkeypatch.setattr(flex_cuda, "COMPILE_BACKEND", counter)
    monkeypatch.setattr(attention, "compiles_flex", lambda device: True)
    monkeypatch.setattr(torch_flex, "_validate_device", lambda *a: None)
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    real = flex_cuda.run_compiled

    def spy(q, k, v, inputs, scale, sinks):
        keys.append((*flex_cuda.graph_key(q, k, v, inputs, sinks), flex_cuda.inductor_split(q)))
        return real(q, k, v, inputs, scale, sinks)

    monkeypatch.setattr(flex_cuda, "run_compiled", spy)
    return counter, keys


@pytest.fixture
def emulated(monkeypatch):
    yield emulate(monkeypatch)


@pytest.fixture
def emulated_eager(monkeypatch):
    """Dynamo's front end only (the graph runs eagerly, flex's own autograd): for arithmetic checks in fp64."""
    yield emulate(monkeypatch, "eager")
    torch._dynamo.reset()
    flex_cuda.compiled.cache_clear()


def _padded(seq, pads, seed, device="cpu"):
    ids = torch.randint(0, 128, (len(pads), seq), generator=torch.Generator().manual_seed(seed))
    attn = torch.ones_like(ids)
    for row, pad in enumerate(pads):
        attn[row, :pad] = 0
    return ids.to(device), attn.to(device)


def _rl_sequence(model, device="cpu"):
    """Rollout prefill + multi-turn continuation, old-policy scoring, training steps: varying lengths, padded and
    unpadded, batch 1 and 4, grad and no grad, packed rows (an overlay); every model call hits sliding and full."""
    lengths = set()
    with torch.no_grad():
        for seq, pads in ((150, (0, 7, 30, 12)), (170, (3, 0, 0, 41))):  # prefill of a group, then a second turn
            ids, attn = _padded(seq, pads, seq, device)
            cache = DynamicCache(config=model.config)
            model(input_ids=ids, attention_mask=attn, cache=cache, use_cache=True)
            more, _ = _padded(40, (0, 0, 0, 0), seq + 1, device)
            attn = torch.cat([attn, torch.ones_like(more)], 1)
            model(input_ids=more, attention_mask=attn, cache=cache)
            for step in range(2):  # decode steps (one query each: the forced flex kernel takes them too)
                one, _ = _padded(1, (0, 0, 0, 0), seq + 2 + step, device)
                attn = torch.cat([attn, torch.ones_like(one)], 1)
                model(input_ids=one, attention_mask=attn, cache=cache)
            lengths |= {seq, seq + 40, seq + 42}
        for seq, pads in ((230, (0, 5, 60, 9)), (301, (0, 0, 0, 0))):  # scoring with the old policy / reference
            model(*_padded(seq, pads, seq, device))
            lengths.add(seq)
    for seq, pads in ((230, (0, 33)), (260, (0, 0)), (301, (17, 2)), (170, (0,)), (199, (0,))):  # training steps
        ids, attn = _padded(seq, pads, seq, device)
        model(input_ids=ids, attention_mask=attn, labels=ids).loss.backward()
        lengths.add(seq)
    for docs in ((90, 110), (130, 70, 60)):  # padding-free packed rows (position_ids restart per document)
        position_ids = torch.cat([torch.arange(n) for n in docs])[None]
        ids = torch.randint(0, 128, position_ids.shape, generator=torch.Generator().manual_seed(len(docs)))
        ids, position_ids = ids.to(device), position_ids.to(device)
        model(input_ids=ids, position_ids=position_ids, labels=ids).loss.backward()
        lengths.add(sum(docs))
    _checkpointed_step(model, *_padded(210, (0, 19), 210, device))
    lengths.add(210)
    return lengths


def _checkpointed_step(model, ids, attn):
    """A training step under non-reentrant activation checkpointing (the trainer's default): the layers' forward,
    flex included, is recomputed in the backward. Its gradients must equal the plain step's."""
    def grads():
        model.zero_grad()
        model(input_ids=ids, attention_mask=attn, labels=ids).loss.backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    was_training = model.training
    model.train()
    plain = grads()
    model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    try:
        assert model.is_gradient_checkpointing
        checkpointed = grads()
    finally:
        model.gradient_checkpointing_disable()
        model.train(was_training)
    assert plain.keys() == checkpointed.keys() and plain
    for name, grad in plain.items():
        torch.testing.assert_close(checkpointed[name], grad, atol=1e-5, rtol=1e-4, msg=lambda m, n=name: f"{n}: {m}")


def test_rl_call_sequence_compiles_a_bounded_known_set_of_graphs(emulated):
    counter, keys = emulated
    _, model = _pair("gpt_oss")  # sliding-8 and full layers, sinks
    torch_flex._WARNINGS_SHOWN.discard("flex_attention_performance")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=UNCOMPILED)  # an eager flex call would raise here
        lengths = _rl_sequence(model)
    assert len(lengths) >= 8 and len(keys) >= 20
    # one graph per GraphKey (grad mode, requires_grad, sizes 1 incl. a decode step's one query, overlay code),
    # none for lengths, padding, offsets, the layer type or activation checkpointing
    graphs, dynamo_keys = flex_cuda.compiled_graph_count(), {key[:-1] for key in keys}
    print(f"compiled graphs: {graphs} for {len(keys)} flex calls over lengths {sorted(lengths)}; "
          f"with Inductor's q_len < 128 split at most {len(set(keys))}")
    assert graphs == len(dynamo_keys), (graphs, sorted(dynamo_keys, key=str))
    assert graphs <= 7 and len(set(keys)) <= flex_cuda.MAX_GRAPHS // 8  # 6 before decode steps had a key
    before = graphs
    _rl_sequence(model)  # a second epoch: nothing new
    assert flex_cuda.compiled_graph_count() == before


def test_emulated_compiled_path_matches_eager_with_gradients(emulated):
    eager, ours = _pair("sinkmoe")  # prefix 3 on sliding layers
    ids, attn, labels = _batch(seq=150, left_pad=20)
    out_e = eager(input_ids=ids, attention_mask=attn, labels=labels)
    out_o = ours(input_ids=ids, attention_mask=attn, labels=labels)
    valid = attn.bool()
    torch.testing.assert_close(out_o.logits[valid], out_e.logits[valid], atol=1e-5, rtol=0)
    out_e.loss.backward()
    out_o.loss.backward()
    grads = dict(ours.named_parameters())
    for name, p in eager.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(grads[name].grad, p.grad, atol=1e-5, rtol=0, msg=lambda m, n=name: f"{n}: {m}")
    # the full layers' analytic mask, and the sliding layers' prefix overlay evaluated exactly: a left-padded row's
    # prefix starts at its first real token (VisiblePrefix with `start`)
    assert flex_cuda.compiled_graph_count() == 2


def _call(q, k, v, mask, sinks):
    inputs = flex_cuda.flex_inputs(mask, "cpu", sinks is not None)
    return flex_cuda.run_compiled(q, k, v, inputs, 16**-0.5, sinks)


def test_eager_flex_is_a_hard_error_not_a_dense_fallback(emulated):
    q, k, v = (torch.randn(2, 4, 200, 16) for _ in range(3))
    mask = SinkFlexMask(2, 200, 200, 0, 0, None, 0, None, None)
    with torch.compiler.set_stance("force_eager"), pytest.raises(flex_cuda.FlexNotCompiledError, match="uncompiled"):
        _call(q, k, v, mask, torch.zeros(4))


def test_recompile_limit_is_a_hard_error(emulated, monkeypatch):
    monkeypatch.setattr(flex_cuda, "MAX_GRAPHS", 2)
    mask = SinkFlexMask(2, 200, 200, 0, 0, None, 0, None, None)
    for dtype in (torch.float32, torch.float64):  # two graphs: the limit
        _call(*(torch.randn(2, 4, 200, 16, dtype=dtype) for _ in range(3)), mask, torch.zeros(4))
    with pytest.raises(flex_cuda.FlexNotCompiledError, match="exceeded 2 graphs"):
        _call(*(torch.randn(2, 4, 200, 16, dtype=torch.bfloat16) for _ in range(3)), mask, torch.zeros(4))


def test_padded_batches_reuse_cached_tables(monkeypatch):
    """A padded RL batch builds its tables once per layer type, and the next padded batch of that length none."""
    flex_cuda.TABLES.clear()
    builds = lambda: flex_cuda.TABLES.builds - start  # noqa: E731
    start = flex_cuda.TABLES.builds
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    eager, ours = _pair("gpt_oss")
    with torch.no_grad():
        for step, pads in enumerate(((0, 7, 30), (12, 0, 55), (3, 3, 0))):
            ids, attn = _padded(200, pads, step)
            logits = ours(input_ids=ids, attention_mask=attn).logits
            want = eager(input_ids=ids, attention_mask=attn).logits
            torch.testing.assert_close(logits[attn.bool()], want[attn.bool()], atol=1e-5, rtol=0)
            assert builds() == 2, step  # sliding + full, built at step 0 only
        ours(*_padded(200, (0, 0, 0), 9))  # unpadded: full tiles skip the mask_mod, its own tables
    assert builds() == 4 and all(t[0].shape[:2] == (1, 1) for t in flex_cuda.TABLES.values())


def _dense_mod(inputs, b, q_len, kv_len):
    mod = data_mask(inputs.params, inputs.rows, inputs.extra)
    grid = (torch.arange(b)[:, None, None], torch.zeros((), dtype=torch.long),
            torch.arange(q_len)[None, :, None], torch.arange(kv_len)[None, None, :])
    return torch.broadcast_to(mod(*grid), (b, q_len, kv_len))


TILE_CASES = list(itertools.product(
    # q_len, kv_len, q_offset, kv_offset; the last two: sliding KV cache (window - 1 old keys, then the new turn)
    [(300, 300, 0, 0), (3, 300, 297, 0), (40, 256, 216, 0), (256, 256, 0, 0), (255, 255, 0, 0),
     (40, 47, 150, 143), (200, 236, 150, 114)],
    [None, 37, 128],  # window
    [0, 130],  # prefix
    [None, (0, 150), (5, 40)],  # padding of row 1 (start, end) or none
    [True, False],  # sink slot
))


@pytest.mark.parametrize("shape,window,prefix,pad,sink", TILE_CASES)
def test_tile_kinds_against_dense_mask_mod_on_every_tile(shape, window, prefix, pad, sink):
    """Unlisted tiles hold no visible pair and "full" tiles (no mask_mod on CUDA) are entirely visible, for every
    row of the batch, with the mask_mod evaluated densely; the mask_mod itself equals the oracle."""
    q_len, kv_len, q_off, kv_off = shape
    padding = None
    if pad is not None:
        padding = torch.ones(2, kv_len, dtype=torch.bool)
        padding[1, : pad[0]] = False
        padding[1, min(pad[1], kv_len):] = False
    mask = SinkFlexMask(2, q_len, kv_len, q_off, kv_off, window, prefix, padding, None)
    inputs = flex_cuda.flex_inputs(mask, "cpu", sink)
    total = kv_len + int(sink)
    dense = _dense_mod(inputs, 2, q_len, total)
    want = reference_visible(q_len, kv_len, q_off, kv_off, window, prefix, padding)[:, 0]
    assert torch.equal(dense[..., :kv_len], want.expand(2, -1, -1))
    if sink:
        assert dense[..., kv_len].all()
    kv_num, kv_idx, full_num, full_idx = inputs.tables[:4]
    partial = torch_flex._ordered_to_dense(kv_num, kv_idx, kv_idx.shape[-1])[0, 0].bool()
    full = torch_flex._ordered_to_dense(full_num, full_idx, full_idx.shape[-1])[0, 0].bool()
    bs = flex_cuda.FLEX_BLOCK
    assert partial.shape == (-(-q_len // bs), -(-total // bs)) and not (partial & full).any()
    for i, j in itertools.product(range(partial.shape[0]), range(partial.shape[1])):
        tile = dense[:, i * bs : (i + 1) * bs, j * bs : (j + 1) * bs]
        if not (partial[i, j] or full[i, j]):
            assert not tile.any(), ("skipped tile has visible pairs", i, j)
        if full[i, j]:
            assert tile.all() and tile.shape[-1] == bs, ("full tile is not entirely visible", i, j)
    # the transposed tables (backward) list the same tiles
    q_tab = torch_flex._ordered_to_dense(inputs.tables[4], inputs.tables[5], inputs.tables[5].shape[-1])[0, 0]
    assert torch.equal(q_tab.bool().T, partial)


def test_qkv_reach_flex_in_one_dtype_under_autocast(monkeypatch):
    """fp32 weights under bf16 autocast: RoPE leaves q/k fp32, v comes out bf16; flex must see one dtype."""
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    seen = []
    real = flex_cuda.flex_sink_attention
    monkeypatch.setattr(flex_cuda, "flex_sink_attention", lambda q, k, v, *a: seen.append((q.dtype, k.dtype, v.dtype))
                        or real(q, k, v, *a))
    _, ours = _pair("gpt_oss")
    ids, attn, _ = _batch(seq=40, left_pad=5)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        ours(input_ids=ids, attention_mask=attn)
    assert seen and set(seen) == {(torch.bfloat16,) * 3}
    assert attention.common_dtype(torch.ones(1), torch.ones(1), torch.ones(1, dtype=torch.bfloat16)) == torch.float32


@pytest.mark.parametrize("window,pad", [(None, 0), (37, 23)])
def test_sink_as_extra_key_is_exact_in_fp64_with_gradients(emulated_eager, window, pad):
    """The kernel's arithmetic (zero-value sink key, score_mod, dsink through flex) against the oracle, in fp64."""
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 4, 300, 16, generator=g, dtype=torch.float64).requires_grad_() for _ in range(3))
    k2, v2 = k[:, :2].detach().requires_grad_(), v[:, :2].detach().requires_grad_()  # GQA 4/2
    sinks = (torch.randn(4, generator=g, dtype=torch.float64) * 2).requires_grad_()
    padding = torch.ones(2, 300, dtype=torch.bool)
    padding[1, :pad] = False
    mask = SinkFlexMask(2, 300, 300, 0, 0, window, 5, padding if pad else None, None)
    inputs = flex_cuda.flex_inputs(mask, "cpu", True)
    out = flex_cuda.run_compiled(q, k2, v2, inputs, 0.25, sinks)
    visible = reference_visible(300, 300, window=window, prefix=5, padding=padding)
    ref = reference_attention(q, k2, v2, visible, sinks, scale=0.25)
    rows = visible.any(-1, keepdim=True)
    # fp64 throughout, the sink logit included (an fp32 sink logit was off by ~3e-8 here and ~1e-5 on its gradient)
    torch.testing.assert_close(out * rows, ref * rows, atol=1e-10, rtol=0)
    grad = torch.randn(ref.shape, generator=g, dtype=torch.float64)
    got = torch.autograd.grad((out * grad * rows).sum(), [q, k2, v2, sinks])
    want = torch.autograd.grad((ref * grad * rows).sum(), [q, k2, v2, sinks])
    for name, a, b in zip("qkvs", got, want, strict=True):
        assert (a - b).abs().max() < 1e-10, (name, (a - b).abs().max().item())


def test_mask_lengths_must_match_query_and_key(monkeypatch):
    """The sink key goes at index key.shape[2]: a mask (or BlockMask) of other lengths is refused, not run."""
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    q, k, v = (torch.randn(1, 4, n, 16) for n in (20, 21, 21))
    module, sinks = torch.nn.Module(), torch.zeros(4)
    with torch.no_grad():
        attention.sink_flex_attention_forward(module, q, k, v, SinkFlexMask(1, 20, 21, 1, 0, None, 0, None, None),
                                              s_aux=sinks)
        with pytest.raises(ValueError, match="kv_len 20 but query has 20 and key 21"):
            attention.sink_flex_attention_forward(module, q, k, v, SinkFlexMask(1, 20, 20, 0, 0, None, 0, None, None),
                                                  s_aux=sinks)
        short = create_block_mask(lambda b, h, q_idx, kv_idx: kv_idx <= q_idx, 1, 1, 20, 20, device="cpu")
        with pytest.raises(ValueError, match=r"seq_lengths \(20, 20\) must equal \(q_len, kv_len\) = \(20, 21\)"):
            attention.sink_flex_attention_forward(module, q, k, v, short, s_aux=sinks)


def test_user_block_mask_with_non_square_blocks(monkeypatch):
    """BLOCK_SIZE=(128, 64): the q and kv block sizes both reach flex (read as square, queries past 64 of each
    q block would see the key blocks of the wrong rows)."""
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    g = torch.Generator().manual_seed(3)
    q, k, v = (torch.randn(2, 4, 300, 16, generator=g, dtype=torch.float64) for _ in range(3))
    sinks = torch.randn(4, generator=g, dtype=torch.float64)
    window = lambda b, h, q_idx, kv_idx: (kv_idx <= q_idx) & (kv_idx > q_idx - 50)  # noqa: E731
    block_mask = create_block_mask(window, 1, 1, 300, 300, device="cpu", BLOCK_SIZE=(128, 64))
    inputs = flex_cuda.inputs_from_block_mask(block_mask, 2, True)
    assert inputs.block == (128, 64) and inputs.tables[1].shape[-2:] == (3, 5)  # 300 keys + sink in 64-key blocks
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=UNCOMPILED)
        out, _ = attention.sink_flex_attention_forward(torch.nn.Module(), q, k, v, block_mask, scaling=0.25,
                                                       s_aux=sinks)
    ref = reference_attention(q, k, v, reference_visible(300, 300, window=50), sinks, scale=0.25).transpose(1, 2)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=0)  # the sink logit enters flex in fp32


@pytest.mark.parametrize("arch", ["gpt_oss", "sinkmoe"])
def test_cached_continuation_on_flex_matches_eager(arch, monkeypatch):
    """Prefill of a padded group, then a 40-token turn on the KV cache, on (uncompiled, no_grad) flex: the cached
    masks (q/kv offsets, sliding cache layers of window - 1 + 40 keys) give eager's logits."""
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    eager, ours = _pair(arch)
    ids, attn = _padded(150, (0, 7, 30), 5)
    more, _ = _padded(40, (0, 0, 0), 6)
    full_attn = torch.cat([attn, torch.ones_like(more)], 1)
    logits = []
    with torch.no_grad(), warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=UNCOMPILED)
        for model in (eager, ours):
            cache = model.model.new_cache() if arch == "sinkmoe" else DynamicCache(config=model.config)
            first = model(input_ids=ids, attention_mask=attn, cache=cache, use_cache=True).logits
            second = model(input_ids=more, attention_mask=full_attn, cache=cache).logits
            logits.append((first[attn.bool()], second))
    assert cache.get_seq_length() == 190
    for got, want in zip(logits[1], logits[0], strict=True):
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
