"""The SinkMoe causal LM: RMSNorm, RoPE, GQA attention with a learned sink logit per head, sliding and full layers
with an always-visible prefix, and a top-k routed MoE MLP on transformers' experts interface.

Attention dispatches through `ALL_ATTENTION_FUNCTIONS` exactly as transformers' gpt-oss does (`s_aux`,
`sliding_window`), so eager here is the reference and any registered backend (`sink_flex`, flex, sdpa-less) plugs in.
Tensor/expert parallel plans, quantization and sequence classification heads are left out.
"""

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint
from transformers import initialization as init
from transformers.cache_utils import Cache, DynamicCache
from transformers.generation import GenerationMixin
from transformers.integrations import use_experts_implementation
from transformers.masking_utils import create_causal_mask, create_sliding_window_causal_mask
from transformers.modeling_layers import GradientCheckpointingLayer
from transformers.modeling_outputs import MoeCausalLMOutputWithPast, MoeModelOutputWithPast
from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS, PreTrainedModel
from transformers.models.mixtral.modeling_mixtral import load_balancing_loss_func
from transformers.utils.deprecation import deprecate_kwarg
from transformers.utils.output_capturing import OutputRecorder, capture_outputs

from .configuration_sinkmoe import SinkMoeConfig
from .sink_flex import VisiblePrefix


class SinkMoeRMSNorm(nn.Module):
    def __init__(self, hidden_size: int, eps: float = 1e-5):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(hidden_size))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Normalize in fp32: bf16 variance of wide activations loses the small components.
        h = x.float()
        h = h * torch.rsqrt(h.pow(2).mean(-1, keepdim=True) + self.eps)
        return (self.weight * h).to(x.dtype)


class SinkMoeRotaryEmbedding(nn.Module):
    def __init__(self, config: SinkMoeConfig):
        super().__init__()
        self.inv_freq = nn.Buffer(self.frequencies(config), persistent=False)

    @staticmethod
    def frequencies(config: SinkMoeConfig) -> torch.Tensor:
        dim = config.head_dim
        return 1.0 / (config.rope_parameters["rope_theta"] ** (torch.arange(0, dim, 2, dtype=torch.float) / dim))

    @torch.no_grad()
    def forward(self, x: torch.Tensor, position_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        freqs = position_ids[..., None].float() * self.inv_freq.to(x.device)
        return freqs.cos().to(x.dtype), freqs.sin().to(x.dtype)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate the two halves of each head (NeoX layout); cos/sin are [B, S, D/2] and broadcast over heads."""
    cos, sin = cos.unsqueeze(1), sin.unsqueeze(1)
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((x1 * cos - x2 * sin, x2 * cos + x1 * sin), dim=-1)


def eager_attention_forward(
    module: nn.Module,
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    attention_mask: torch.Tensor | None,
    scaling: float,
    dropout: float = 0.0,
    s_aux: torch.Tensor | None = None,
    **kwargs,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense attention with a zero-value sink column per head: the reference every other backend must match.

    The mask (causal, window, prefix and padding) arrives fully built from the model's mask functions.
    """
    groups = query.shape[1] // key.shape[1]
    key, value = key.repeat_interleave(groups, dim=1), value.repeat_interleave(groups, dim=1)
    scores = torch.matmul(query, key.transpose(2, 3)) * scaling
    if attention_mask is not None:
        scores = scores + attention_mask[..., : key.shape[-2]]
    if s_aux is not None:
        sink = s_aux.reshape(1, -1, 1, 1).expand(*scores.shape[:-1], 1).to(scores.dtype)
        scores = torch.cat([scores, sink], dim=-1)
    probs = F.softmax(scores - scores.amax(dim=-1, keepdim=True), dim=-1, dtype=torch.float32).to(query.dtype)
    if s_aux is not None:
        probs = probs[..., :-1]
    probs = F.dropout(probs, p=dropout, training=module.training)
    return torch.matmul(probs, value).transpose(1, 2).contiguous(), probs


class SinkMoeAttention(nn.Module):
    def __init__(self, config: SinkMoeConfig, layer_idx: int):
        super().__init__()
        self.config = config
        self.layer_idx = layer_idx
        self.head_dim = config.head_dim
        self.num_key_value_groups = config.num_attention_heads // config.num_key_value_heads
        self.scaling = self.head_dim**-0.5
        self.is_causal = True
        self.sliding_window = config.sliding_window if config.layer_types[layer_idx] == "sliding_attention" else None
        h, hkv, d, bias = config.num_attention_heads, config.num_key_value_heads, self.head_dim, config.attention_bias
        self.q_proj = nn.Linear(config.hidden_size, h * d, bias=bias)
        self.k_proj = nn.Linear(config.hidden_size, hkv * d, bias=bias)
        self.v_proj = nn.Linear(config.hidden_size, hkv * d, bias=bias)
        self.o_proj = nn.Linear(h * d, config.hidden_size, bias=bias)
        self.sinks = nn.Parameter(torch.zeros(h))

    def forward(
        self,
        hidden_states: torch.Tensor,
        position_embeddings: tuple[torch.Tensor, torch.Tensor],
        attention_mask: torch.Tensor | None,
        cache: Cache | None = None,
        **kwargs,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        shape = (*hidden_states.shape[:-1], -1, self.head_dim)
        q = self.q_proj(hidden_states).view(shape).transpose(1, 2)
        k = self.k_proj(hidden_states).view(shape).transpose(1, 2)
        v = self.v_proj(hidden_states).view(shape).transpose(1, 2)
        cos, sin = position_embeddings
        q, k = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
        if cache is not None:
            k, v = cache.update(k, v, self.layer_idx)

        attention: Callable = ALL_ATTENTION_FUNCTIONS.get_interface(
            self.config._attn_implementation, eager_attention_forward
        )
        out, weights = attention(
            self,
            q,
            k,
            v,
            attention_mask,
            dropout=self.config.attention_dropout if self.training else 0.0,
            scaling=self.scaling,
            sliding_window=self.sliding_window,
            s_aux=self.sinks,
            **kwargs,
        )
        return self.o_proj(out.reshape(*hidden_states.shape[:-1], -1)), weights


@use_experts_implementation(is_concatenated=True, is_transposed=False, has_bias=False)
class SinkMoeExperts(nn.Module):
    """Expert weights as 3D tensors, [gate; up] concatenated, so `grouped_mm` / `batched_mm` apply unchanged."""

    def __init__(self, config: SinkMoeConfig):
        super().__init__()
        e, h, i = config.num_local_experts, config.hidden_size, config.intermediate_size
        self.num_experts = e
        self.gate_up_proj = nn.Parameter(torch.empty(e, 2 * i, h))
        self.down_proj = nn.Parameter(torch.empty(e, h, i))
        self.alpha, self.limit = config.swiglu_alpha, config.swiglu_limit

    def _apply_gate(self, gate_up: torch.Tensor) -> torch.Tensor:
        # gpt-oss's clamped SwiGLU: the clamp keeps rare huge activations from blowing up bf16 training.
        gate, up = gate_up.chunk(2, dim=-1)
        gate = gate.clamp(max=self.limit)
        up = up.clamp(-self.limit, self.limit)
        return (up + 1) * gate * torch.sigmoid(gate * self.alpha)

    def forward(self, hidden_states: torch.Tensor, top_k_index: torch.Tensor, top_k_weights: torch.Tensor):
        out = torch.zeros_like(hidden_states)
        for e in top_k_index.unique().tolist():
            token, slot = torch.where(top_k_index == e)
            h = self._apply_gate(F.linear(hidden_states[token], self.gate_up_proj[e]))
            h = F.linear(h, self.down_proj[e]) * top_k_weights[token, slot, None]
            out.index_add_(0, token, h.to(out.dtype))
        return out


class SinkMoeRouter(nn.Module):
    def __init__(self, config: SinkMoeConfig):
        super().__init__()
        self.top_k = config.num_experts_per_tok
        self.weight = nn.Parameter(torch.zeros(config.num_local_experts, config.hidden_size))
        self.bias = nn.Parameter(torch.zeros(config.num_local_experts))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        logits = F.linear(x, self.weight, self.bias)
        top_value, top_index = torch.topk(logits, self.top_k, dim=-1)
        return logits, F.softmax(top_value, dim=-1, dtype=torch.float32).to(x.dtype), top_index


class SinkMoeSparseMoeBlock(nn.Module):
    def __init__(self, config: SinkMoeConfig):
        super().__init__()
        self.router = SinkMoeRouter(config)
        self.experts = SinkMoeExperts(config)

    def forward(self, hidden_states: torch.Tensor) -> torch.Tensor:
        flat = hidden_states.reshape(-1, hidden_states.shape[-1])
        _, weights, index = self.router(flat)
        return self.experts(flat, index, weights).reshape(hidden_states.shape)


class SinkMoeDecoderLayer(GradientCheckpointingLayer):
    def __init__(self, config: SinkMoeConfig, layer_idx: int):
        super().__init__()
        self.self_attn = SinkMoeAttention(config, layer_idx)
        self.mlp = SinkMoeSparseMoeBlock(config)
        self.input_layernorm = SinkMoeRMSNorm(config.hidden_size, config.rms_norm_eps)
        self.post_attention_layernorm = SinkMoeRMSNorm(config.hidden_size, config.rms_norm_eps)

    def forward(
        self,
        hidden_states: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        position_embeddings: tuple[torch.Tensor, torch.Tensor] | None = None,
        cache: Cache | None = None,
        **kwargs,
    ) -> torch.Tensor:
        attn, _ = self.self_attn(self.input_layernorm(hidden_states), position_embeddings, attention_mask, cache, **kwargs)
        hidden_states = hidden_states + attn
        return hidden_states + self.mlp(self.post_attention_layernorm(hidden_states))


class SinkMoePreTrainedModel(PreTrainedModel):
    config: SinkMoeConfig
    base_model_prefix = "model"
    supports_gradient_checkpointing = True
    _no_split_modules = ["SinkMoeDecoderLayer"]
    _supports_sdpa = False
    _supports_flash_attn = False
    _supports_flex_attn = True
    _supports_attention_backend = True
    _can_record_outputs = {
        "router_logits": OutputRecorder(SinkMoeRouter, index=0),
        "hidden_states": SinkMoeDecoderLayer,
        "attentions": SinkMoeAttention,
    }
    _keep_in_fp32_modules = ["input_layernorm", "post_attention_layernorm", "norm"]

    def _init_weights(self, module):
        super()._init_weights(module)
        std = self.config.initializer_range
        if isinstance(module, SinkMoeExperts):
            init.normal_(module.gate_up_proj, mean=0.0, std=std)
            init.normal_(module.down_proj, mean=0.0, std=std)
        elif isinstance(module, SinkMoeAttention):
            init.normal_(module.sinks, mean=0.0, std=std)
        elif isinstance(module, SinkMoeRouter):
            init.normal_(module.weight, mean=0.0, std=std)
            init.zeros_(module.bias)
        elif isinstance(module, SinkMoeRotaryEmbedding):
            # A non-persistent buffer is not in the checkpoint: from_pretrained leaves it uninitialized otherwise.
            init.copy_(module.inv_freq, module.frequencies(self.config))


def left_padding(attention_mask) -> torch.Tensor | None:
    """Each row's count of leading pad slots in a 2D mask, or None when no row starts with one. The visible prefix is
    each row's first real tokens, so a left-padded row must not spend it on pad slots."""
    if not isinstance(attention_mask, torch.Tensor) or attention_mask.dim() != 2 or bool(attention_mask[:, 0].all()):
        return None
    return (attention_mask.cumsum(-1) == 0).sum(-1)


class SinkMoeModel(SinkMoePreTrainedModel):
    def __init__(self, config: SinkMoeConfig):
        super().__init__(config)
        self.embed_tokens = nn.Embedding(config.vocab_size, config.hidden_size, config.pad_token_id)
        self.layers = nn.ModuleList(SinkMoeDecoderLayer(config, i) for i in range(config.num_hidden_layers))
        self.norm = SinkMoeRMSNorm(config.hidden_size, config.rms_norm_eps)
        self.rotary_emb = SinkMoeRotaryEmbedding(config)
        self.gradient_checkpointing = False
        self.post_init()

    def new_cache(self) -> DynamicCache:
        """A KV cache that fits this config: with a visible prefix, sliding layers must keep the prefix's keys, which
        a sliding-window cache would evict, so every layer keeps full keys then (masks still bound the attention)."""
        return DynamicCache() if self.config.visible_prefix_length else DynamicCache(config=self.config)

    def layer_masks(self, inputs_embeds, attention_mask, cache, position_ids) -> dict:
        """The attention mask of each layer type, built by the registered mask functions of the attention in use
        (SinkFlexMasks for sink_flex, tensors for eager); a dict passed in (e.g. by `generate`) is kept."""
        if isinstance(attention_mask, dict):  # already built, e.g. by `generate`
            return attention_mask
        kw = {"config": self.config, "inputs_embeds": inputs_embeds, "attention_mask": attention_mask, "cache": cache,
              "position_ids": position_ids}
        p = self.config.visible_prefix_length
        overlay = VisiblePrefix(p, left_padding(attention_mask)) if p else None
        return {
            "full_attention": create_causal_mask(**kw),
            "sliding_attention": create_sliding_window_causal_mask(**kw, or_mask_function=overlay),
        }

    @capture_outputs
    @deprecate_kwarg("past_key_values", "5.40.0", new_name="cache")  # transformers 5 renamed it; keep old callers
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Cache | None = None,
        inputs_embeds: torch.Tensor | None = None,
        use_cache: bool | None = None,
        **kwargs,
    ) -> MoeModelOutputWithPast:
        if (input_ids is None) == (inputs_embeds is None):
            raise ValueError("Pass exactly one of input_ids or inputs_embeds")
        use_cache = self.config.use_cache if use_cache is None else use_cache
        if use_cache and cache is None and not self.training:
            cache = self.new_cache()
        if cache is not None and self.config.visible_prefix_length and any(getattr(cache, "is_sliding", [])):
            raise ValueError(
                "visible_prefix_length > 0 needs full-length caches on sliding layers (a sliding cache evicts the "
                "prefix); build the cache with model.model.new_cache()"
            )
        if inputs_embeds is None:
            inputs_embeds = self.embed_tokens(input_ids)
        if position_ids is None:
            past = cache.get_seq_length() if cache is not None else 0
            position_ids = torch.arange(inputs_embeds.shape[1], device=inputs_embeds.device)[None] + past

        masks = self.layer_masks(inputs_embeds, attention_mask, cache, position_ids)
        position_embeddings = self.rotary_emb(inputs_embeds, position_ids)
        hidden_states = inputs_embeds
        for layer, layer_type in zip(self.layers, self.config.layer_types, strict=True):
            hidden_states = layer(
                hidden_states,
                attention_mask=masks[layer_type],
                position_embeddings=position_embeddings,
                cache=cache,
                **kwargs,
            )
        return MoeModelOutputWithPast(last_hidden_state=self.norm(hidden_states), cache=cache)


def _chunk_nll(hidden: torch.Tensor, weight: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    return F.cross_entropy(F.linear(hidden, weight).float(), targets, reduction="sum")


def chunked_causal_lm_loss(hidden_states: torch.Tensor, weight: torch.Tensor, labels: torch.Tensor, chunk: int,
                           num_items_in_batch: torch.Tensor | int | None = None, ignore_index: int = -100,
                           shift_labels: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
    """transformers' causal-LM loss (`ForCausalLMLoss`: shifted labels, fp32 cross-entropy, mean over scored tokens
    or sum / `num_items_in_batch`) computed `chunk` scored tokens at a time, each chunk's logits recomputed in
    backward instead of saved, so at most [chunk, vocab] logits exist. Liger's fused linear cross-entropy does this
    in Triton; this plain-PyTorch form runs on CPU and needs no extra dependency."""
    if shift_labels is None:
        shift_labels = F.pad(labels, (0, 1), value=ignore_index)[..., 1:]
    targets = shift_labels.reshape(-1).to(hidden_states.device)
    scored = targets != ignore_index
    hidden, targets = hidden_states.reshape(-1, hidden_states.shape[-1])[scored], targets[scored]
    total = hidden_states.flatten()[:1].float().sum() * 0  # connected to the graph even when nothing is scored
    for start in range(0, hidden.shape[0], chunk):
        part = slice(start, start + chunk)
        total = total + checkpoint(_chunk_nll, hidden[part], weight, targets[part], use_reentrant=False)
    if num_items_in_batch is None:
        return total / scored.sum()
    if torch.is_tensor(num_items_in_batch):
        num_items_in_batch = num_items_in_batch.to(total.device)
    return total / num_items_in_batch


class SinkMoeForCausalLM(SinkMoePreTrainedModel, GenerationMixin):
    _tied_weights_keys = {"lm_head.weight": "model.embed_tokens.weight"}

    def __init__(self, config: SinkMoeConfig):
        super().__init__(config)
        self.model = SinkMoeModel(config)
        self.lm_head = nn.Linear(config.hidden_size, config.vocab_size, bias=False)
        self.post_init()

    def _prepare_cache_for_generation(self, generation_config, model_kwargs, *args, **kwargs):
        # generate() would build a sliding-window cache from the config; a visible prefix needs ours.
        if (
            self.config.visible_prefix_length
            and model_kwargs.get("cache") is None
            and generation_config.use_cache
            and generation_config.cache_implementation in (None, "dynamic")
        ):
            model_kwargs["cache"] = self.model.new_cache()
        return super()._prepare_cache_for_generation(generation_config, model_kwargs, *args, **kwargs)

    @deprecate_kwarg("past_key_values", "5.40.0", new_name="cache")
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Cache | None = None,
        inputs_embeds: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        use_cache: bool | None = None,
        logits_to_keep: int | torch.Tensor = 0,
        skip_logits: bool | None = None,
        **kwargs,
    ) -> MoeCausalLMOutputWithPast:
        """With `config.loss_chunk_size > 0` and `labels` in training (`skip_logits=None`), the loss is computed in
        chunks of the sequence and `logits` is None (Liger's `skip_logits` convention): the [tokens, vocab] logits,
        their log-softmax and their gradient never exist at once. `skip_logits=True` asks for it (in chunks of
        `loss_chunk_size`, or 1024 when that is 0), `skip_logits=False` returns the logits as always."""
        out = self.model(
            input_ids=input_ids,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            inputs_embeds=inputs_embeds,
            use_cache=use_cache,
            **kwargs,
        )
        every_position = isinstance(logits_to_keep, int) and logits_to_keep == 0
        if skip_logits is None:
            skip_logits = self.training and labels is not None and every_position and self.config.loss_chunk_size > 0
        if skip_logits and (labels is None or not every_position):
            raise ValueError("skip_logits=True needs labels and logits_to_keep=0: it returns the loss of every position")
        logits = loss = None
        if skip_logits:
            loss = chunked_causal_lm_loss(out.last_hidden_state, self.lm_head.weight, labels,
                                          self.config.loss_chunk_size or 1024, **kwargs)
        else:
            keep = slice(-logits_to_keep, None) if isinstance(logits_to_keep, int) else logits_to_keep
            logits = self.lm_head(out.last_hidden_state[:, keep, :])
            if labels is not None:
                loss = self.loss_function(logits, labels, self.config.vocab_size, **kwargs)
        aux_loss = None
        if out.router_logits is not None:
            mask = attention_mask if isinstance(attention_mask, torch.Tensor) and attention_mask.dim() == 2 else None
            if mask is not None:  # with a cache the 2D mask also covers past keys; the router saw only new tokens
                mask = mask[:, -out.router_logits[0].shape[0] // mask.shape[0] :]
            aux_loss = load_balancing_loss_func(
                out.router_logits, self.config.num_local_experts, self.config.num_experts_per_tok, mask
            )
            if loss is not None:
                loss = loss + self.config.router_aux_loss_coef * aux_loss.to(loss.device)
        return MoeCausalLMOutputWithPast(
            loss=loss,
            aux_loss=aux_loss,
            logits=logits,
            cache=out.cache,
            hidden_states=out.hidden_states,
            attentions=out.attentions,
            router_logits=out.router_logits,
        )


__all__ = ["SinkMoeForCausalLM", "SinkMoeModel", "SinkMoePreTrainedModel"]
