"""What keeps training memory past attention down: the chunked `labels` loss (no [tokens, vocab] logits), the
`grouped_mm_recompute` experts (intermediates recomputed in backward, piece by piece) and the CPU tiles of TRL's fused
LM head. Each is checked against an independent reference: transformers' own causal-LM loss on full logits, the
experts classes' own eager loops, a dense fp64 log-softmax."""

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from transformers import AutoModelForCausalLM, GptOssConfig
from transformers.loss.loss_utils import ForCausalLMLoss
from trl.kernels import chunked_logprob

from modeling_sinkmoe import SinkMoeConfig, SinkMoeForCausalLM
from modeling_sinkmoe import experts as experts_module
from modeling_sinkmoe.modeling_sinkmoe import chunked_causal_lm_loss
from trainer import adapter

SMALL = dict(vocab_size=97, hidden_size=32, intermediate_size=32, num_hidden_layers=2, num_attention_heads=4,
             num_key_value_heads=2, num_local_experts=4, num_experts_per_tok=2, sliding_window=4)


def grads_of(loss, *tensors):
    return torch.autograd.grad(loss, tensors)


@pytest.mark.parametrize("num_items", [None, 13])
@pytest.mark.parametrize("chunk", [1, 4, 7, 1000])
def test_chunked_loss_equals_transformers_loss_on_full_logits(chunk, num_items):
    torch.manual_seed(0)
    hidden = torch.randn(2, 9, 8, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(11, 8, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(0, 11, (2, 9))
    labels[0, :3] = -100  # a prompt that is not scored
    labels[1, 5] = -100
    items = None if num_items is None else torch.tensor(num_items)
    want = ForCausalLMLoss(hidden @ weight.T, labels, 11, num_items_in_batch=items)
    got = chunked_causal_lm_loss(hidden, weight, labels, chunk, num_items_in_batch=items)
    torch.testing.assert_close(got, want, rtol=1e-6, atol=0)  # both upcast the logits to fp32
    for g, w in zip(grads_of(got, hidden, weight), grads_of(want, hidden, weight), strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-7)


def test_a_batch_with_nothing_scored_still_backpropagates():
    hidden = torch.randn(1, 4, 3, requires_grad=True)
    loss = chunked_causal_lm_loss(hidden, torch.randn(5, 3), torch.full((1, 4), -100), 2, num_items_in_batch=1)
    loss.backward()
    assert loss.item() == 0 and torch.equal(hidden.grad, torch.zeros_like(hidden))


def test_chunked_loss_takes_pre_shifted_labels():
    torch.manual_seed(1)
    hidden, weight = torch.randn(1, 6, 4), torch.randn(5, 4)
    shifted = torch.tensor([[1, 2, -100, 4, 0, -100]])
    want = ForCausalLMLoss(hidden @ weight.T, None, 5, shift_labels=shifted)
    torch.testing.assert_close(chunked_causal_lm_loss(hidden, weight, None, 2, shift_labels=shifted), want)


def test_training_loss_skips_logits_and_matches_the_full_logits_path():
    torch.manual_seed(0)
    model = SinkMoeForCausalLM(SinkMoeConfig(**SMALL, loss_chunk_size=3)).train()
    x = torch.randint(0, SMALL["vocab_size"], (2, 10))
    labels = x.clone()
    labels[:, :4] = -100
    chunked = model(x, labels=labels, output_router_logits=True)
    assert chunked.logits is None and chunked.aux_loss is not None
    params = [p for p in model.parameters() if p.requires_grad]
    got = grads_of(chunked.loss, *params)
    full = model(x, labels=labels, output_router_logits=True, skip_logits=False)
    assert full.logits.shape == (2, 10, SMALL["vocab_size"])
    torch.testing.assert_close(chunked.loss, full.loss)
    for g, w in zip(got, grads_of(full.loss, *params), strict=True):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-7)
    assert model.eval()(x, labels=labels).logits is not None  # evaluation keeps transformers' outputs
    model.config.loss_chunk_size = 0  # the default: transformers' outputs
    assert model(x, labels=labels).logits is not None
    assert SinkMoeConfig(**SMALL).loss_chunk_size == 0


def test_the_chunked_loss_saves_no_logits_for_backward():
    torch.manual_seed(0)
    model = SinkMoeForCausalLM(SinkMoeConfig(**SMALL, loss_chunk_size=4)).train()
    x = torch.randint(0, SMALL["vocab_size"], (2, 16))
    for skip, expect_logits in ((False, True), (None, False)):
        shapes = []

        def pack(t, shapes=shapes):
            shapes.append(t.shape)
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            model(x, labels=x, skip_logits=skip)
        vocab_wide = [s for s in shapes if s and s[-1] == SMALL["vocab_size"] and s.numel() > 4 * SMALL["vocab_size"]]
        assert bool(vocab_wide) == expect_logits, (skip, vocab_wide)


def test_skip_logits_without_labels_or_with_logits_to_keep_is_refused():
    model = SinkMoeForCausalLM(SinkMoeConfig(**SMALL, loss_chunk_size=4)).train()
    x = torch.randint(0, SMALL["vocab_size"], (1, 5))
    with pytest.raises(ValueError, match="skip_logits"):
        model(x, skip_logits=True)
    with pytest.raises(ValueError, match="skip_logits"):
        model(x, labels=x, skip_logits=True, logits_to_keep=2)
    with pytest.raises(ValueError, match="loss_chunk_size"):
        SinkMoeConfig(**SMALL, loss_chunk_size=-1)


def sinkmoe_config():
    return SinkMoeConfig(**SMALL)


def gpt_oss_config():
    return GptOssConfig(**{k: v for k, v in SMALL.items() if k != "sliding_window"}, sliding_window=4,
                        layer_types=["sliding_attention", "full_attention"], head_dim=8)


@pytest.mark.parametrize("piece", [5, 2048])  # 24 tokens: pieces of 5, 5, 5, 5, 4, or one piece
@pytest.mark.parametrize("make_config", [sinkmoe_config, gpt_oss_config])
def test_recomputed_experts_give_the_eager_experts_loss_and_gradients(make_config, piece, monkeypatch):
    monkeypatch.setattr(experts_module, "TOKENS_PER_PIECE", piece)
    x = torch.randint(0, SMALL["vocab_size"], (2, 12))
    results = {}
    for impl in ("eager", "grouped_mm_recompute"):
        torch.manual_seed(0)
        model = AutoModelForCausalLM.from_config(make_config(), experts_implementation=impl).train()
        with torch.no_grad():  # router biases off zero, so tokens spread over experts unevenly
            for name, p in model.named_parameters():
                if "router" in name and "bias" in name:
                    p.normal_(0, 1)
        loss = model(x, labels=x).loss
        loss.backward()
        results[impl] = loss.detach(), {n: p.grad for n, p in model.named_parameters()}
    (want, want_grads), (got, got_grads) = results["eager"], results["grouped_mm_recompute"]
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    assert any("experts" in n for n in want_grads)
    for name, grad in want_grads.items():
        torch.testing.assert_close(got_grads[name], grad, rtol=1e-4, atol=1e-6, msg=name)


def test_recomputed_experts_save_only_their_inputs():
    """Per token and top-k slot the grouped_mm experts save several [rows, width] tensors; recomputed, none."""
    saved = {}
    for impl in ("grouped_mm", "grouped_mm_recompute"):
        torch.manual_seed(0)
        model = AutoModelForCausalLM.from_config(SinkMoeConfig(**SMALL), experts_implementation=impl).train()
        experts = model.model.layers[0].mlp.experts
        tokens = torch.randn(64, SMALL["hidden_size"], requires_grad=True)
        index = torch.randint(0, 4, (64, 2))
        weights = torch.rand(64, 2)
        sizes = []

        def pack(t, sizes=sizes):
            sizes.append(t.numel())
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            experts(tokens, index, weights).sum()
        saved[impl] = sum(sizes) - sum(p.numel() for p in experts.parameters())
    assert saved["grouped_mm"] > 10 * 64 * SMALL["hidden_size"]
    assert saved["grouped_mm_recompute"] <= 64 * SMALL["hidden_size"] + 64 * 2 * 2


def test_recomputed_experts_run_backward_one_piece_at_a_time(monkeypatch):
    """Backward recomputes the experts in pieces of TOKENS_PER_PIECE tokens and finishes each piece's grouped GEMMs
    before it starts the next piece's, so it never holds more than one piece's intermediates."""
    monkeypatch.setattr(experts_module, "TOKENS_PER_PIECE", 10)
    torch.manual_seed(0)
    model = AutoModelForCausalLM.from_config(SinkMoeConfig(**SMALL), experts_implementation="grouped_mm_recompute")
    experts = model.model.layers[0].mlp.experts
    tokens = torch.randn(15, SMALL["hidden_size"], requires_grad=True)  # pieces of 10 and 5 tokens: 20 and 10 rows
    index, weights = torch.randint(0, 4, (15, 2)), torch.rand(15, 2)
    rows = []

    class GroupedGemmRows(TorchDispatchMode):  # the (token, slot) rows each grouped GEMM of backward works on
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func is torch.ops.aten._grouped_mm.default:
                rows.append(next(d for a in args if isinstance(a, torch.Tensor) for d in a.shape if d in (10, 20, 30)))
            return func(*args, **(kwargs or {}))

    out = experts(tokens, index, weights)
    with GroupedGemmRows():
        out.pow(2).sum().backward()
    # the last piece first (autograd runs the latest nodes first): recompute (2 GEMMs) and backward (4) of each
    assert rows == [10] * 6 + [20] * 6


def test_lm_head_tiles_fit_the_vocabulary_on_cpu(monkeypatch):
    for vocab, tokens in ((97, 4096), (2048, 1024), (49152, 256)):  # 2**21 logits a tile, within 256..4096
        adapter.fit_lm_head_tile(_Head(vocab), torch.device("cpu"))
        assert chunked_logprob.TOKEN_CHUNK_SIZE == tokens, vocab
    monkeypatch.setattr(chunked_logprob, "_use_triton", lambda device: True)  # Triton folds a tile in one kernel
    chunked_logprob.TOKEN_CHUNK_SIZE = 4096
    adapter.fit_lm_head_tile(_Head(49152), torch.device("cpu"))
    assert chunked_logprob.TOKEN_CHUNK_SIZE == 4096


class _Head(torch.nn.Module):
    def __init__(self, vocab):
        super().__init__()
        self.head = torch.nn.Linear(4, vocab, bias=False)

    def get_output_embeddings(self):
        return self.head


@pytest.mark.parametrize("tile_tokens", [7, 4096])
def test_trls_fused_head_with_small_tiles_equals_dense_fp64(tile_tokens, monkeypatch):
    """The tile only cuts the same sums differently: log-probs, entropy and gradients against a dense fp64 reference."""
    monkeypatch.setattr(chunked_logprob, "TOKEN_CHUNK_SIZE", tile_tokens)
    g = torch.Generator().manual_seed(0)
    hidden = torch.randn(50, 16, generator=g, requires_grad=True)
    weight = torch.randn(300, 16, generator=g, requires_grad=True)
    targets = torch.randint(0, 300, (50,), generator=g)
    logps, entropy, *_ = chunked_logprob.ChunkedLogProbFunction.apply(hidden, weight, None, targets, 0.7, 128, None,
                                                                      1.0, ("log_probs", "entropy"))
    w_lp, w_ent = torch.randn(50, generator=g), torch.randn(50, generator=g)
    (logps * w_lp + entropy * w_ent).sum().backward()
    h64, W64 = hidden.detach().double().requires_grad_(), weight.detach().double().requires_grad_()
    log_p = torch.log_softmax(h64 @ W64.T / 0.7, dim=-1)
    want_lp, want_ent = log_p.gather(1, targets[:, None]).squeeze(1), -(log_p.exp() * log_p).sum(-1)
    (want_lp * w_lp.double() + want_ent * w_ent.double()).sum().backward()
    torch.testing.assert_close(logps.double(), want_lp, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(entropy.double(), want_ent, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(hidden.grad.double(), h64.grad, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(weight.grad.double(), W64.grad, rtol=1e-4, atol=1e-5)
