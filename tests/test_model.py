"""SinkMoe as a transformers model family: config checks, Auto round trip, masks, cache, generate, experts, LoRA."""

import pytest
import torch
from transformers import AutoConfig, AutoModelForCausalLM

from modeling_sinkmoe import SinkMoeConfig, SinkMoeForCausalLM

SMALL = dict(vocab_size=97, hidden_size=32, intermediate_size=32, num_hidden_layers=2, num_attention_heads=4,
             num_key_value_heads=2, num_local_experts=4, num_experts_per_tok=2, sliding_window=4)


def small_model(**overrides) -> SinkMoeForCausalLM:
    torch.manual_seed(0)
    model = SinkMoeForCausalLM(SinkMoeConfig(**{**SMALL, **overrides})).eval()
    with torch.no_grad():  # non-zero sinks and router biases, so a bug in their handling shows
        for module in model.modules():
            if hasattr(module, "sinks"):
                module.sinks.normal_(0, 1)
    return model


@pytest.mark.parametrize(
    "field,value",
    [
        ("layer_types", ["sliding_attention", "local"]),
        ("layer_types", ["full_attention"]),
        ("sliding_window", 0),
        ("visible_prefix_length", -1),
        ("num_experts_per_tok", 5),
        ("num_key_value_heads", 3),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SinkMoeConfig(**{**SMALL, field: value})


def test_auto_classes_round_trip(tmp_path):
    model = small_model(visible_prefix_length=2)
    model.save_pretrained(tmp_path)
    assert AutoConfig.from_pretrained(tmp_path).visible_prefix_length == 2
    loaded = AutoModelForCausalLM.from_pretrained(tmp_path).eval()
    assert type(loaded) is SinkMoeForCausalLM
    x = torch.randint(0, SMALL["vocab_size"], (2, 11))
    torch.testing.assert_close(loaded(x).logits, model(x).logits, rtol=0, atol=0)


def reference_visible(q_len: int, window: int, prefix: int) -> torch.Tensor:
    """Which keys each query may see, written out with loops: causal AND (inside the window OR in the prefix)."""
    allowed = torch.zeros(q_len, q_len, dtype=torch.bool)
    for q in range(q_len):
        for k in range(q + 1):
            allowed[q, k] = q - k < window or k < prefix
    return allowed


@pytest.mark.parametrize("prefix", [0, 3])
def test_sliding_layer_sees_exactly_window_and_prefix(prefix):
    """One sliding layer: an output position changes when, and only when, a key it may see changes."""
    model = small_model(num_hidden_layers=1, layer_types=["sliding_attention"], visible_prefix_length=prefix)
    n = 12
    x = torch.randint(0, SMALL["vocab_size"], (1, n))
    base = model(x, use_cache=False).logits[0]
    seen = torch.zeros(n, n, dtype=torch.bool)
    for k in range(n):
        x2 = x.clone()
        x2[0, k] = (x2[0, k] + 1) % SMALL["vocab_size"]
        seen[:, k] = (model(x2, use_cache=False).logits[0] - base).abs().amax(-1) > 1e-5  # float noise is ~1e-7
    assert torch.equal(seen, reference_visible(n, SMALL["sliding_window"], prefix))


def test_full_layer_is_causal():
    model = small_model(num_hidden_layers=1, layer_types=["full_attention"])
    x = torch.randint(0, SMALL["vocab_size"], (1, 9))
    base = model(x, use_cache=False).logits[0]
    x2 = x.clone()
    x2[0, 4] += 1
    changed = (model(x2, use_cache=False).logits[0] - base).abs().amax(-1) > 1e-5
    assert changed.tolist() == [False] * 4 + [True] * 5


def greedy_without_cache(model, x, steps):
    for _ in range(steps):
        nxt = model(x, use_cache=False).logits[:, -1].argmax(-1, keepdim=True)
        x = torch.cat([x, nxt], dim=1)
    return x


@pytest.mark.parametrize("prefix", [0, 2])
def test_generate_with_cache_equals_greedy_without(prefix):
    # A window of 4 and 12 new tokens: the decode runs well past the window, where a sliding cache evicts keys.
    model = small_model(visible_prefix_length=prefix)
    x = torch.randint(1, SMALL["vocab_size"], (2, 5))
    out = model.generate(x, attention_mask=torch.ones_like(x), max_new_tokens=12, do_sample=False,
                         eos_token_id=None, pad_token_id=0)
    assert torch.equal(out, greedy_without_cache(model, x, 12))


def test_prefix_rejects_a_sliding_cache():
    from transformers import DynamicCache

    model = small_model(visible_prefix_length=2)
    with pytest.raises(ValueError, match="visible_prefix_length"):
        model(torch.ones(1, 3, dtype=torch.long), cache=DynamicCache(config=model.config))


@pytest.mark.parametrize("attn", ["eager", "sink_flex"])
@pytest.mark.parametrize("prefix", [0, 5])
def test_left_padding_matches_unpadded(prefix, attn):
    """Padding keys are never seen, and the visible prefix is each row's first real tokens: in a batch whose rows
    are left-padded by different amounts every row gets what it gets alone (the window of 4 is shorter than the
    rows, so a prefix counted in key indices would differ)."""
    torch.manual_seed(1)
    rows = [torch.randint(1, SMALL["vocab_size"], (n,)) for n in (12, 9, 5)]
    model = small_model(visible_prefix_length=prefix)
    model.set_attn_implementation(attn)
    width = max(len(r) for r in rows)
    padded = torch.stack([torch.cat([torch.zeros(width - len(r), dtype=torch.long), r]) for r in rows])
    mask = torch.stack([torch.cat([torch.zeros(width - len(r), dtype=torch.long), torch.ones_like(r)]) for r in rows])
    positions = (mask.cumsum(-1) - 1).clamp(min=0)
    got = model(padded, attention_mask=mask, position_ids=positions, use_cache=False).logits
    for i, r in enumerate(rows):
        want = model(r[None], use_cache=False).logits[0]
        torch.testing.assert_close(got[i, width - len(r):], want, rtol=1e-5, atol=1e-5, msg=f"row {i}")


def test_left_padded_prefix_keeps_the_sliding_layers_window_bound():
    """sink_flex evaluates a left-padded batch's prefix exactly, yet still visits only the window and the first
    (latest start + prefix) keys of a sliding layer, not every causal tile."""
    model = small_model(visible_prefix_length=5)
    model.set_attn_implementation("sink_flex")
    mask = torch.ones(3, 30, dtype=torch.long)
    mask[1, :4], mask[2, :9] = 0, 0
    x = torch.randint(1, SMALL["vocab_size"], (3, 30))
    embeds = model.model.embed_tokens(x)
    sliding = model.model.layer_masks(embeds, mask, None, torch.arange(30)[None])["sliding_attention"]
    assert (sliding.window, sliding.prefix, sliding.extra is not None) == (SMALL["sliding_window"], 5 + 9, True)
    unpadded = model.model.layer_masks(embeds, None, None, torch.arange(30)[None])["sliding_attention"]
    assert (unpadded.window, unpadded.prefix, unpadded.extra) == (SMALL["sliding_window"], 5, None)


@pytest.mark.parametrize("impl", ["batched_mm", "grouped_mm"])
def test_experts_implementations_agree_with_eager(impl):
    model = small_model()
    x = torch.randint(0, SMALL["vocab_size"], (2, 7))
    model.set_experts_implementation("eager")
    want = model(x).logits
    model.set_experts_implementation(impl)
    torch.testing.assert_close(model(x).logits, want, rtol=1e-5, atol=1e-5)


def test_router_aux_loss_is_added_when_asked():
    model = small_model()
    x = torch.randint(0, SMALL["vocab_size"], (2, 7))
    plain = model(x, labels=x)
    with_aux = model(x, labels=x, output_router_logits=True)
    assert plain.aux_loss is None and with_aux.aux_loss > 0
    torch.testing.assert_close(with_aux.loss, plain.loss + model.config.router_aux_loss_coef * with_aux.aux_loss)


def test_generate_with_router_logits_on_and_left_padding():
    """SFTTrainer saves `output_router_logits=True`; decoding then sees a 2D mask longer than the new tokens."""
    model = small_model()
    x = torch.randint(1, SMALL["vocab_size"], (2, 6))
    mask = torch.ones_like(x)
    mask[0, :2] = 0
    want = model.generate(x, attention_mask=mask, max_new_tokens=5, do_sample=False)
    model.config.output_router_logits = True
    torch.testing.assert_close(model.generate(x, attention_mask=mask, max_new_tokens=5, do_sample=False), want)
    padded = model(x, attention_mask=mask, output_router_logits=True).aux_loss
    unmasked = model(x, output_router_logits=True).aux_loss
    assert not torch.allclose(padded, unmasked)  # pad tokens are left out of the load-balancing statistics


def test_gradient_checkpointing_gives_the_same_gradients():
    x = torch.randint(0, SMALL["vocab_size"], (2, 9))
    grads = []
    for checkpointing in (False, True):
        model = small_model().train()
        if checkpointing:
            model.activation_checkpointing_enable()
        model(x, labels=x).loss.backward()
        grads.append({n: p.grad for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 0
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], rtol=1e-5, atol=1e-6, msg=name)


def test_lora_on_attention_and_experts_trains_one_step():
    from peft import LoraConfig, get_peft_model

    model = small_model().train()
    lora = LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "k_proj", "v_proj", "o_proj"],
                      target_parameters=["mlp.experts.gate_up_proj", "mlp.experts.down_proj"])
    model = get_peft_model(model, lora)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n for n in trainable)
    assert any("experts" in n for n in trainable) and any("q_proj" in n for n in trainable)
    x = torch.randint(0, SMALL["vocab_size"], (2, 9))
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    opt = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.1)
    loss = model(x, labels=x).loss
    loss.backward()
    opt.step()
    moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert any("lora_B" in n for n in moved) and moved <= trainable
    assert model(x, labels=x).loss < loss


def test_incremental_decode_with_the_legacy_cache_kwarg_matches_a_full_forward():
    from transformers import DynamicCache

    model = small_model()
    x = torch.randint(0, SMALL["vocab_size"], (1, 9))
    cache = DynamicCache(config=model.config)
    with pytest.warns(FutureWarning):  # `past_key_values` still works, renamed `cache` in transformers 5
        model(x[:, :8], past_key_values=cache)
    step = model(x[:, 8:], cache=cache).logits[:, -1]
    assert cache.get_seq_length() == 9
    torch.testing.assert_close(step, model(x, use_cache=False).logits[:, -1], rtol=1e-5, atol=1e-5)
