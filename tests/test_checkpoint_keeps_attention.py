"""Activation checkpointing with sink_flex's `keep_attention`: the recompute gets each attention call's results back
instead of computing them again, and the loss and every gradient are those of plain checkpointing and of no
checkpointing (the reference)."""

import functools

import pytest
import torch
from transformers import GptOssConfig, GptOssForCausalLM

from modeling_sinkmoe import SinkMoeConfig, SinkMoeForCausalLM
from modeling_sinkmoe.sink_flex import blockwise, keep_attention, prefix_tree_block_mask, sdpa

SMALL = dict(vocab_size=97, hidden_size=32, intermediate_size=32, num_hidden_layers=2, num_attention_heads=4,
             num_key_value_heads=2, num_local_experts=4, num_experts_per_tok=2, sliding_window=8)
MODELS = {
    "sinkmoe": lambda: SinkMoeForCausalLM(SinkMoeConfig(**SMALL, visible_prefix_length=3)),
    "gpt-oss": lambda: GptOssForCausalLM(GptOssConfig(**SMALL, layer_types=["sliding_attention", "full_attention"])),
}


def _count_kernel_forwards(monkeypatch) -> dict:
    counts = {"flash parts": 0, "blockwise": 0}

    def counted(name, fn):
        @functools.wraps(fn)
        def run(*args, **kwargs):
            counts[name] += 1
            return fn(*args, **kwargs)
        return run

    monkeypatch.setattr(sdpa, "_parts_forward", counted("flash parts", sdpa._parts_forward))
    monkeypatch.setattr(blockwise, "_forward", counted("blockwise", blockwise._forward))
    return counts


def _loss_and_grads(model, ids, masks, checkpoint_kwargs):
    model.zero_grad()
    if checkpoint_kwargs is None:
        model.gradient_checkpointing_disable()
    else:
        model.gradient_checkpointing_enable(gradient_checkpointing_kwargs=checkpoint_kwargs)
    out = model(input_ids=ids, labels=ids, **masks)
    out.loss.backward()
    return out.loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("rows", ["causal", "prefix tree"])
@pytest.mark.parametrize("arch", list(MODELS))
def test_recompute_reuses_attention_and_gradients_do_not_change(arch, rows, monkeypatch):
    torch.manual_seed(0)
    model = MODELS[arch]().train()
    model.config._attn_implementation = "sink_flex"
    ids = torch.randint(0, 97, (1, 40))
    masks = {}
    if rows == "prefix tree":  # a 16-token prompt shared by two 12-token branches, as the GRPO packer lays it out
        reach = torch.tensor([40] * 16 + [28] * 12 + [40] * 12)
        position = torch.cat([torch.arange(16), torch.arange(16, 28), torch.arange(16, 28)])
        masks = {"position_ids": position[None], "attention_mask": {
            "full_attention": prefix_tree_block_mask(position, reach, None, 0),
            "sliding_attention": prefix_tree_block_mask(position, reach, 8, getattr(model.config,
                                                                                   "visible_prefix_length", 0))}}
    want = _loss_and_grads(model, ids, masks, None)
    plain = _loss_and_grads(model, ids, masks, {"use_reentrant": False})
    counts = _count_kernel_forwards(monkeypatch)
    kept = _loss_and_grads(model, ids, masks, {"use_reentrant": False, "context_fn": keep_attention})
    # one full and one sliding layer, each computed once: in the forward, not again in the recompute (a sliding
    # layer's band is flash parts too, in a causal row and in a prefix tree, but not with a visible prefix)
    band = not getattr(model.config, "visible_prefix_length", 0)
    once = {"flash parts": 2, "blockwise": 0} if band else {"flash parts": 1, "blockwise": 1}
    assert counts == once
    for got in (plain, kept):
        torch.testing.assert_close(got[0], want[0], rtol=0, atol=1e-6)
        assert got[1].keys() == want[1].keys()
        for name in want[1]:
            torch.testing.assert_close(got[1][name], want[1][name], rtol=1e-5, atol=1e-6, msg=name)
    counts.update({"flash parts": 0, "blockwise": 0})
    _loss_and_grads(model, ids, masks, {"use_reentrant": False})
    assert counts == {k: 2 * n for k, n in once.items()}  # plain checkpointing computes attention twice


def test_keep_attention_is_inert_outside_a_checkpoint_and_serializable():
    import json

    from modeling_sinkmoe.sink_flex.checkpointing import kept_or_computed

    calls = []
    assert kept_or_computed(lambda: calls.append(1) or (torch.ones(1),))[0].item() == 1 and calls == [1]
    assert json.loads(json.dumps({"context_fn": keep_attention})) == {"context_fn": "sink_flex.keep_attention"}
    forward, recompute = keep_attention()
    assert forward is not recompute


def test_the_trainer_adds_keep_attention_to_non_reentrant_checkpointing(tmp_path):
    from trainer import MultiTurnGRPOConfig
    from trainer.trainer import _keep_attention_in_checkpoints

    def config(**kwargs):
        return MultiTurnGRPOConfig(output_dir=str(tmp_path), use_cpu=True, report_to=[], activation_checkpointing=True,
                                   **kwargs)

    args = config()
    _keep_attention_in_checkpoints(args)
    assert args.activation_checkpointing_kwargs == {"use_reentrant": False, "context_fn": keep_attention}
    assert args.gradient_checkpointing_kwargs is args.activation_checkpointing_kwargs  # what TRL re-enables with
    assert "sink_flex.keep_attention" in args.to_json_string()  # TensorBoard logs the arguments as JSON
    reentrant = config(activation_checkpointing_kwargs={"use_reentrant": True})
    _keep_attention_in_checkpoints(reentrant)  # torch refuses a context_fn there (TRL forces it for PEFT + ZeRO-3)
    assert reentrant.activation_checkpointing_kwargs == {"use_reentrant": True}
    assert config().checkpoint_keeps_attention
