"""What only a CUDA GPU runs: the compiled FlexAttention kernel of sink_flex (forward, backward through the LSE, bf16),
its BlockMask broadcast/caching, GQA without K/V copies, the decode path, and whole models vs eager on the GPU.

Skipped without a GPU (tests/conftest.py); run with ``pytest -m cuda`` or ``python tests/gpu_check.py``.
fp32 tolerances are 1e-4 here (Triton's fp32 dot products and reduction order differ more from fp64 than CPU's).
"""

import pytest
import torch
from sink_reference import reference_attention, reference_visible
from test_sink_flex_kernels import CASES, D, _Module, _padding
from test_sink_flex_models import _batch, _pair
from transformers.models.gpt_oss.modeling_gpt_oss import eager_attention_forward as gpt_oss_eager

from modeling_sinkmoe.sink_flex import SinkFlexMask, attention, flex_cuda

pytestmark = pytest.mark.cuda
CUDA = "cuda"


def _inputs(b, h, hkv, sq, skv, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    make = lambda *shape: torch.randn(*shape, generator=g).to(CUDA, dtype).requires_grad_()  # noqa: E731
    return make(b, h, sq, D), make(b, hkv, skv, D), make(b, hkv, skv, D), make(h).float().detach().requires_grad_()


def _case(case, dtype=torch.float32):
    b, h, hkv, sq, skv, window, prefix, left = case
    q, k, v, sinks = _inputs(b, h, hkv, sq, skv, dtype)
    pad = _padding(b, skv, left)
    mask = SinkFlexMask(b, sq, skv, skv - sq, 0, window, prefix, None if pad.all() else pad.to(CUDA), None)
    visible = reference_visible(sq, skv, skv - sq, 0, window, prefix, pad).to(CUDA)
    return (q, k, v, sinks), mask, visible


@pytest.mark.parametrize("case", CASES[:4], ids=[f"case{i}" for i in range(4)])
def test_compiled_flex_forward_backward_matches_reference(case):
    (q, k, v, sinks), mask, visible = _case(case)
    module = _Module(q.shape[1], k.shape[1])
    out, _ = attention.sink_flex_attention_forward(module, q, k, v, mask, scaling=D**-0.5, s_aux=sinks)
    ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
    rows = visible.any(-1, keepdim=True).transpose(1, 2)
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-4, rtol=0)
    grad = torch.randn(ref.shape, generator=torch.Generator(CUDA).manual_seed(1), device=CUDA, dtype=ref.dtype)
    want = torch.autograd.grad((ref * grad * rows).sum(), [q, k, v, sinks])
    got = torch.autograd.grad((out * grad * rows).sum(), [q, k, v, sinks])
    for name, g_got, g_want in zip("qkvs", got, want, strict=True):
        err = (g_got.double() - g_want).abs().max().item()
        assert err <= 1e-4 * max(1.0, g_want.abs().max().item()), (name, err)


def test_compiled_flex_bf16_no_worse_than_eager_bf16():
    (q, k, v, sinks), mask, visible = _case((2, 8, 2, 1000, 1000, 128, 0, 37), dtype=torch.bfloat16)
    sinks = sinks.detach().bfloat16()
    module = _Module(8, 2, sinks)
    ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
    rows = visible.any(-1, keepdim=True).transpose(1, 2)
    additive = torch.zeros(visible.shape, device=CUDA, dtype=torch.bfloat16).masked_fill(~visible, -1e30)
    with torch.no_grad():
        eager, _ = gpt_oss_eager(module, q, k, v, additive, scaling=D**-0.5)
    ours, _ = attention.sink_flex_attention_forward(module, q, k, v, mask, scaling=D**-0.5, s_aux=sinks)
    err_e = ((eager.double() - ref) * rows).abs().max()
    err_o = ((ours.double() - ref) * rows).abs().max()
    assert err_o <= 1.0 * err_e, (err_o, err_e)


def test_tables_broadcast_and_cached_across_layers_steps_and_padded_batches(monkeypatch):
    flex_cuda.TABLES.clear()
    builds = lambda: flex_cuda.TABLES.builds - start  # noqa: E731
    start = flex_cuda.TABLES.builds
    eager, ours = _pair("gpt_oss")
    ours.to(CUDA)
    ids = torch.randint(0, 128, (2, 300), device=CUDA)
    for _ in range(2):  # two training steps, two layer types, no padding
        ours(input_ids=ids, labels=ids).loss.backward()
    assert builds() == 2
    attn = torch.ones_like(ids)
    for left in (140, 7):  # two padded batches of one length: tables built for the first only
        attn[1] = 1
        attn[1, :left] = 0
        ours(input_ids=ids, attention_mask=attn, labels=ids).loss.backward()
    assert builds() == 4 and all(t[0].shape[:2] == (1, 1) for t in flex_cuda.TABLES.values())


def test_gqa_reaches_flex_without_repeated_kv(monkeypatch):
    seen = []
    real = flex_cuda.run_compiled
    monkeypatch.setattr(flex_cuda, "run_compiled", lambda q, k, *a: seen.append(k.shape) or real(q, k, *a))
    _, ours = _pair("gpt_oss")
    ours.to(CUDA)
    ids = torch.randint(0, 128, (1, 200), device=CUDA)
    ours(input_ids=ids, labels=ids).loss.backward()
    assert seen and all(shape[1] == ours.config.num_key_value_heads for shape in seen)


def test_rl_sequence_never_runs_flex_uncompiled_and_graphs_stay_bounded():
    """The CPU emulation's call sequence on the GPU with Inductor: no uncompiled-flex warning, and exactly the graphs
    the emulation predicts: at least its dynamo graphs, at most those split by Inductor's ``q_len < 128`` guard (the
    only guard Inductor adds while lowering, see modeling_sinkmoe.sink_flex.flex_cuda)."""
    import warnings

    import torch.nn.attention.flex_attention as torch_flex
    from test_sink_flex_compile import UNCOMPILED, _rl_sequence, emulate

    with pytest.MonkeyPatch.context() as patch:  # the prediction: the same sequence, emulated on CPU
        _, cpu_model = _pair("gpt_oss")
        _, keys = emulate(patch)
        _rl_sequence(cpu_model)
        emulated = flex_cuda.compiled_graph_count()
    split = len(set(keys))
    torch._dynamo.reset()
    flex_cuda.compiled.cache_clear()
    _, model = _pair("gpt_oss")
    model.to(CUDA)
    torch_flex._WARNINGS_SHOWN.discard("flex_attention_performance")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=UNCOMPILED)
        _rl_sequence(model, CUDA)
        first = flex_cuda.compiled_graph_count()
        _rl_sequence(model, CUDA)
    assert emulated <= first <= split, (emulated, first, split)
    assert flex_cuda.compiled_graph_count() == first


def test_autocast_fp32_weights_trains_through_flex():
    """fp32 weights under bf16 autocast (the trainer's CUDA default): q/k fp32 after RoPE, v bf16; must not raise
    Inductor's "mixed query, key, and value dtype" and must stay close to eager under the same autocast."""
    eager, ours = _pair("gpt_oss")
    eager.to(CUDA)
    ours.to(CUDA)
    ids, attn, labels = (t.to(CUDA) for t in _batch(seq=300, left_pad=40))
    with torch.autocast("cuda", dtype=torch.bfloat16):
        loss_e = eager(input_ids=ids, attention_mask=attn, labels=labels).loss
        loss_o = ours(input_ids=ids, attention_mask=attn, labels=labels).loss
    loss_o.backward()
    assert abs(loss_o.item() - loss_e.item()) < 0.01 * loss_e.item()
    assert all(torch.isfinite(p.grad).all() for p in ours.parameters() if p.grad is not None)


def test_one_rounding_bf16_output_is_the_rounding_floor():
    """The sink inside flex's fp32 softmax: bf16 output mean error equals the fp64 result rounded to bf16 (within 2%),
    while rounding the un-sinked output first and rescaling (the old path) is measurably worse."""
    (q, k, v, sinks), mask, visible = _case((2, 8, 2, 1000, 1000, 128, 0, 37), dtype=torch.bfloat16)
    module = _Module(8, 2)
    rows = visible.any(-1, keepdim=True).transpose(1, 2)
    with torch.no_grad():
        ours, _ = attention.sink_flex_attention_forward(module, q, k, v, mask, scaling=D**-0.5, s_aux=sinks)
        plain, _ = attention.sink_flex_attention_forward(module, q, k, v, mask, scaling=D**-0.5, s_aux=None)
        ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
        kd = k.double().repeat_interleave(4, 1)
        scores = (q.double() @ kd.transpose(-1, -2) * D**-0.5).masked_fill(~visible, float("-inf"))
        factor = torch.sigmoid(torch.logsumexp(scores, -1) - sinks.double()[:, None]).nan_to_num()  # exact, per row
    twice = (plain.double() * factor.transpose(1, 2)[..., None]).to(torch.bfloat16)
    err = lambda x: ((x.double() - ref) * rows).abs().mean().item()  # noqa: E731
    floor = err(ref.to(torch.bfloat16))
    assert err(ours) <= 1.02 * floor < err(twice), (err(ours), floor, err(twice))


@pytest.mark.parametrize("arch", ["sinkmoe", "gpt_oss", "llama"])
def test_models_on_cuda_match_eager(arch):
    eager, ours = _pair(arch)
    eager.to(CUDA)
    ours.to(CUDA)
    ids, attn, labels = (t.to(CUDA) for t in _batch(seq=300, left_pad=40))
    out_e = eager(input_ids=ids, attention_mask=attn, labels=labels)
    out_o = ours(input_ids=ids, attention_mask=attn, labels=labels)
    valid = attn.bool()
    torch.testing.assert_close(out_o.logits[valid], out_e.logits[valid], atol=1e-4, rtol=0)
    out_e.loss.backward()
    out_o.loss.backward()
    grads = dict(ours.named_parameters())
    for name, p in eager.named_parameters():
        if p.grad is not None:
            torch.testing.assert_close(
                grads[name].grad, p.grad, atol=1e-4, rtol=1e-3, msg=lambda m, n=name: f"{n}: {m}"
            )


@pytest.mark.parametrize("arch", ["sinkmoe", "gpt_oss"])
def test_generate_on_cuda_matches_eager_and_uses_decode_path(arch, monkeypatch):
    calls = []
    real = attention.blockwise_attention
    monkeypatch.setattr(attention, "blockwise_attention", lambda q, *a: calls.append(q.shape[2]) or real(q, *a))
    eager, ours = _pair(arch)
    eager.to(CUDA).eval()
    ours.to(CUDA).eval()
    ids, attn, _ = (t.to(CUDA) for t in _batch(seq=40, left_pad=6))
    kwargs = dict(attention_mask=attn, max_new_tokens=16, do_sample=False, pad_token_id=0)
    with torch.no_grad():
        assert torch.equal(ours.generate(ids, **kwargs), eager.generate(ids, **kwargs))
    assert calls and set(calls) == {1}  # prefill (40 queries) ran on flex, each decode step on the blockwise path


def test_eager_tensor_mask_on_cuda_falls_back_exactly():
    (q, k, v, sinks), _, visible = _case((2, 4, 2, 200, 200, 30, 0, 9))
    out, _ = attention.sink_flex_attention_forward(_Module(4, 2), q, k, v, visible, s_aux=sinks)
    ref = reference_attention(q, k, v, visible, sinks).transpose(1, 2)
    rows = visible.any(-1, keepdim=True).transpose(1, 2)
    torch.testing.assert_close(out.double() * rows, ref * rows, atol=1e-4, rtol=0)
