"""sink_flex inside real models vs transformers' eager, on CPU: SinkMoe (with a visible prefix), GptOss (sinks via
s_aux), and models without sinks (Llama, Qwen3, Mistral); logits, loss and every parameter's gradient in fp32,
bf16 accuracy, greedy generation with KV caches (sliding caches included), loading paths, and the flex kernel run
uncompiled under no_grad."""

import pytest
import torch
from transformers import (
    AutoModelForCausalLM,
    GptOssConfig,
    LlamaConfig,
    MistralConfig,
    Qwen2Config,
    Qwen3Config,
    Qwen3MoeConfig,
)

from modeling_sinkmoe import SinkMoeConfig
from modeling_sinkmoe.sink_flex import blockwise

pytestmark = pytest.mark.filterwarnings("ignore:flex_attention called without torch.compile")


COMMON = dict(
    vocab_size=128, hidden_size=64, num_hidden_layers=2, num_attention_heads=4, num_key_value_heads=2, head_dim=16
)
MOE = dict(
    intermediate_size=64,
    num_local_experts=4,
    num_experts_per_tok=2,
    sliding_window=8,
    layer_types=["sliding_attention", "full_attention"],
)
CONFIGS = {
    "sinkmoe": lambda: SinkMoeConfig(**COMMON, **MOE, visible_prefix_length=3),
    "gpt_oss": lambda: GptOssConfig(**COMMON, **MOE),
    "llama": lambda: LlamaConfig(**COMMON, intermediate_size=128),
    "qwen3": lambda: Qwen3Config(**COMMON, intermediate_size=128),
    "mistral": lambda: MistralConfig(**COMMON, intermediate_size=128, sliding_window=8),
    "qwen2": lambda: Qwen2Config(**COMMON, intermediate_size=128),
    "qwen3_moe": lambda: Qwen3MoeConfig(
        **COMMON, intermediate_size=128, moe_intermediate_size=32, num_experts=4, num_experts_per_tok=2
    ),
}


def _randomize(model, seed=0):
    """Weights large enough that attention (and sinks) visibly move the logits: at init (std 0.02) they barely do."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" in name:
                continue
            std = 1.0 if name.endswith("sinks") else 0.15 if p.dim() >= 2 else 0.05
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return model


def _pair(arch, dtype=torch.float32):
    eager = _randomize(AutoModelForCausalLM.from_config(CONFIGS[arch](), attn_implementation="eager", dtype=dtype))
    ours = AutoModelForCausalLM.from_config(CONFIGS[arch](), attn_implementation="sink_flex", dtype=dtype)
    ours.load_state_dict(eager.state_dict())
    return eager, ours


def _batch(seq=37, left_pad=5, seed=1):
    ids = torch.randint(0, 128, (2, seq), generator=torch.Generator().manual_seed(seed))
    attn = torch.ones_like(ids)
    attn[1, :left_pad] = 0
    labels = ids.masked_fill(attn == 0, -100)
    # the first real token would be predicted from a fully masked (padding) row, whose output is defined as 0 here
    # and as a uniform average in eager: neither means anything, so it carries no loss
    labels[1, left_pad] = -100
    return ids, attn, labels


def _small_blocks(monkeypatch):
    """Several query blocks and key chunks at these short lengths."""
    monkeypatch.setattr(blockwise, "Q_BLOCK", 16)
    monkeypatch.setattr(blockwise, "KV_BLOCK", 8)
    monkeypatch.setattr(blockwise, "KV_CHUNK", 16)


EQUIVALENCE = [(arch, False) for arch in CONFIGS] + [(arch, True) for arch in ("sinkmoe", "gpt_oss", "mistral")]


@pytest.mark.parametrize(
    "arch,small_blocks", EQUIVALENCE, ids=[f"{a}-{'small' if s else 'default'}-blocks" for a, s in EQUIVALENCE]
)
def test_forward_backward_matches_eager_fp32(arch, small_blocks, monkeypatch):
    if small_blocks:
        _small_blocks(monkeypatch)
    eager, ours = _pair(arch)
    ids, attn, labels = _batch()
    out_e = eager(input_ids=ids, attention_mask=attn, labels=labels)
    out_o = ours(input_ids=ids, attention_mask=attn, labels=labels)
    valid = attn.bool()
    assert (out_e.logits[valid] - out_e.logits[valid].mean()).abs().max() > 0.1  # the test can see a difference
    torch.testing.assert_close(out_o.logits[valid], out_e.logits[valid], atol=1e-5, rtol=0)
    torch.testing.assert_close(out_o.loss, out_e.loss, atol=1e-6, rtol=0)
    out_e.loss.backward()
    out_o.loss.backward()
    grads_o = dict(ours.named_parameters())
    checked = 0
    for name, p in eager.named_parameters():
        if p.grad is None:
            assert grads_o[name].grad is None, name
            continue
        torch.testing.assert_close(grads_o[name].grad, p.grad, atol=1e-5, rtol=0, msg=lambda m, n=name: f"{n}: {m}")
        checked += 1
    assert checked >= 10
    if arch in ("sinkmoe", "gpt_oss"):
        assert all(ours.model.layers[i].self_attn.sinks.grad.abs().max() > 1e-4 for i in range(2))


PADDINGS = {"none": [], "left": [(1, 0, 5)], "right": [(0, 30, 37)], "both_and_empty": [(0, 0, 37), (1, 0, 4)],
            "hole": [(1, 10, 12)]}


@pytest.mark.parametrize("padding", PADDINGS)
def test_models_without_sinks_hand_plain_causal_masks_to_fused_sdpa(padding, monkeypatch):
    """No sinks and causal attention over each row's contiguous real tokens: PyTorch's fused SDPA runs (per row when
    padded) instead of the blockwise kernel, still equal to eager on every real token, loss and gradient. A hole in a
    row's real tokens is not plain causal: blockwise runs."""
    from modeling_sinkmoe.sink_flex import attention

    used = {"sdpa": 0, "blockwise": 0}

    def counting(name, fn):
        def call(*args, **kwargs):
            used[name] += 1
            return fn(*args, **kwargs)
        return call

    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention",
                        counting("sdpa", torch.nn.functional.scaled_dot_product_attention))
    monkeypatch.setattr(attention, "blockwise_attention", counting("blockwise", attention.blockwise_attention))
    eager, ours = _pair("qwen3")
    ids = torch.randint(0, 128, (2, 37), generator=torch.Generator().manual_seed(3))
    attn = torch.ones_like(ids)
    for row, start, end in PADDINGS[padding]:
        attn[row, start:end] = 0
    labels = ids.masked_fill(attn == 0, -100)
    labels[:, 1:][attn[:, :-1] == 0] = -100  # predicted from a padding position, whose output means nothing
    out_e, out_o = (m(input_ids=ids, attention_mask=attn, labels=labels) for m in (eager, ours))
    valid = attn.bool()
    torch.testing.assert_close(out_o.logits[valid], out_e.logits[valid], atol=1e-5, rtol=0)
    out_e.loss.backward()
    out_o.loss.backward()
    for (name, p), q in zip(eager.named_parameters(), ours.parameters(), strict=True):
        torch.testing.assert_close(q.grad, p.grad, atol=1e-5, rtol=0, msg=lambda m, n=name: f"{n}: {m}")
    layers = ours.config.num_hidden_layers
    if padding == "hole":
        assert used == {"sdpa": 0, "blockwise": layers}
    else:
        rows_per_call = 1 if padding == "none" else 2 - (padding == "both_and_empty")  # an empty row is skipped
        assert used == {"sdpa": layers * rows_per_call, "blockwise": 0}


def _fp64_reference_error(eager_bf16, ours_bf16, ids, attn):
    ref = AutoModelForCausalLM.from_config(
        eager_bf16.config, attn_implementation="eager", experts_implementation="eager", dtype=torch.float64
    )
    ref.load_state_dict({k: v.double() for k, v in eager_bf16.state_dict().items()})
    valid = attn.bool()
    with torch.no_grad():
        want = ref(input_ids=ids, attention_mask=attn).logits[valid]
        err_e = (eager_bf16(input_ids=ids, attention_mask=attn).logits[valid].double() - want).abs().mean()
        err_o = (ours_bf16(input_ids=ids, attention_mask=attn).logits[valid].double() - want).abs().mean()
    return err_o.item(), err_e.item()


@pytest.mark.parametrize("arch", ["llama", "sinkmoe"])
def test_bf16_error_vs_fp64_no_worse_than_eager_bf16(arch):
    """Model-level: mean |logit error| of sink_flex-bf16 vs an fp64 eager model is at most 1.1x eager-bf16's (the
    non-attention layers round identically in both; attention in sink_flex keeps scores and LSE in fp32)."""
    eager, ours = _pair(arch, dtype=torch.bfloat16)
    ids, attn, _ = _batch(seq=48, left_pad=0)  # fp64 eager turns fully padded rows into NaN (finfo.min + score)
    err_o, err_e = _fp64_reference_error(eager, ours, ids, attn)
    assert err_o <= 1.1 * err_e, (err_o, err_e)


@pytest.mark.parametrize("arch", ["sinkmoe", "gpt_oss", "llama", "mistral"])
def test_greedy_generate_matches_eager(arch):
    eager, ours = _pair(arch)
    eager.eval()
    ours.eval()
    ids, attn, _ = _batch(seq=14, left_pad=4)
    kwargs = dict(attention_mask=attn, max_new_tokens=16, do_sample=False, pad_token_id=0)
    with torch.no_grad():
        tokens_e = eager.generate(ids, **kwargs)
        tokens_o = ours.generate(ids, **kwargs)
    assert tokens_e.shape[1] == 30  # past the sliding window (8): sliding caches and offsets are exercised
    assert torch.equal(tokens_o, tokens_e)


@pytest.mark.parametrize("arch", ["sinkmoe", "gpt_oss"])
def test_flex_kernel_under_no_grad_matches_eager(arch, monkeypatch):
    """The CUDA kernel's code path (analytic BlockMask + FlexAttention + sink rescale), uncompiled on CPU."""
    monkeypatch.setenv("SINK_FLEX_KERNEL", "flex")
    eager, ours = _pair(arch)
    ids, attn, _ = _batch(seq=150, left_pad=20)  # > one 128-block: partial, full and skipped tiles
    valid = attn.bool()
    with torch.no_grad():
        logits_e = eager(input_ids=ids, attention_mask=attn).logits
        logits_o = ours(input_ids=ids, attention_mask=attn).logits
    torch.testing.assert_close(logits_o[valid], logits_e[valid], atol=1e-5, rtol=0)


@pytest.mark.parametrize("arch", ["sinkmoe", "gpt_oss"])
def test_packed_sequences_match_eager(arch):
    """position_ids restarting per document (padding-free packing): masks, windows and SinkMoe's prefix per document."""
    eager, ours = _pair(arch)
    ids = torch.randint(0, 128, (1, 45), generator=torch.Generator().manual_seed(0))
    position_ids = torch.cat([torch.arange(20), torch.arange(25)])[None]
    out_e = eager(input_ids=ids, position_ids=position_ids, labels=ids)
    out_o = ours(input_ids=ids, position_ids=position_ids, labels=ids)
    torch.testing.assert_close(out_o.logits, out_e.logits, atol=1e-5, rtol=0)
    out_e.loss.backward()
    out_o.loss.backward()
    for (name, p), q in zip(eager.named_parameters(), ours.parameters(), strict=True):
        if p.grad is not None:
            torch.testing.assert_close(q.grad, p.grad, atol=1e-5, rtol=0, msg=lambda m, n=name: f"{n}: {m}")


def test_cpu_autocast_bf16_training_step():
    """TRL/accelerate bf16 on CPU autocasts the projections; the kernel keeps its fp32 tiles and stays exact. The
    tolerance is one that a model whose sinks are dropped (s_h = -30: no mass) misses by a wide margin."""
    eager, ours = _pair("gpt_oss")
    ids, attn, labels = _batch()
    valid = attn.bool()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out_e = eager(input_ids=ids, attention_mask=attn, labels=labels)
        out_o = ours(input_ids=ids, attention_mask=attn, labels=labels)
    out_o.loss.backward()
    err = (out_o.logits[valid].float() - out_e.logits[valid].float()).abs().mean().item()
    with torch.no_grad():
        for layer in ours.model.layers:
            layer.self_attn.sinks.fill_(-30.0)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            dropped = ours(input_ids=ids, attention_mask=attn).logits
    err_dropped = (dropped[valid].float() - out_e.logits[valid].float()).abs().mean().item()
    tol = 0.03  # measured: 0.018 with sinks, 0.17 with them dropped (mean |logit difference| to eager-bf16)
    assert err < tol < err_dropped / 3, (err, err_dropped)
    assert torch.isfinite(out_o.loss) and abs(out_o.loss.item() - out_e.loss.item()) < 0.01 * out_e.loss.item()
    assert all(torch.isfinite(p.grad).all() for p in ours.parameters() if p.grad is not None)


def test_from_pretrained_and_set_attn_implementation(tmp_path):
    eager, _ = _pair("gpt_oss")
    eager.save_pretrained(tmp_path)
    loaded = AutoModelForCausalLM.from_pretrained(tmp_path, attn_implementation="sink_flex")
    assert loaded.config._attn_implementation == "sink_flex"
    switched = AutoModelForCausalLM.from_pretrained(tmp_path, attn_implementation="eager")
    switched.set_attn_implementation("sink_flex")
    assert switched.config._attn_implementation == "sink_flex"
    ids, attn, _ = _batch()
    valid = attn.bool()
    with torch.no_grad():
        want = eager(input_ids=ids, attention_mask=attn).logits[valid]
        torch.testing.assert_close(loaded(input_ids=ids, attention_mask=attn).logits[valid], want, atol=1e-5, rtol=0)
        torch.testing.assert_close(switched(input_ids=ids, attention_mask=attn).logits[valid], want, atol=1e-5, rtol=0)


def test_sinkmoe_tiny_checkpoint_loads_with_sink_flex(tmp_path):
    from modeling_sinkmoe.tiny import build_tiny_checkpoint

    path = build_tiny_checkpoint(tmp_path / "ckpt", visible_prefix_length=4, sliding_window=8)
    ours = AutoModelForCausalLM.from_pretrained(path, attn_implementation="sink_flex")
    eager = AutoModelForCausalLM.from_pretrained(path, attn_implementation="eager")
    _randomize(eager)
    ours.load_state_dict(eager.state_dict())
    ids = torch.randint(0, ours.config.vocab_size, (1, 40), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(ours(input_ids=ids).logits, eager(input_ids=ids).logits, atol=1e-5, rtol=0)


def test_dropout_in_training_is_refused():
    cfg = CONFIGS["gpt_oss"]()
    cfg.attention_dropout = 0.1
    model = AutoModelForCausalLM.from_config(cfg, attn_implementation="sink_flex")
    model.train()
    with pytest.raises(ValueError, match="dropout"):
        model(input_ids=torch.zeros(1, 4, dtype=torch.long))
    model.eval()  # eval passes dropout=0.0
    model(input_ids=torch.zeros(1, 4, dtype=torch.long))
