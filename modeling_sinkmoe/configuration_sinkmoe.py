"""Configuration of the SinkMoe causal-LM family: gpt-oss-like attention sinks, sliding/full layers, routed experts.

Everything a shape depends on is validated here, so a bad field fails at construction naming the field instead of
surfacing as a shape error deep in a forward.
"""

from types import MappingProxyType

from huggingface_hub.dataclasses import strict
from transformers import PreTrainedConfig

LAYER_TYPES = ("sliding_attention", "full_attention")


@strict
class SinkMoeConfig(PreTrainedConfig):
    r"""
    vocab_size (`int`): size of the token vocabulary.
    hidden_size (`int`): width of the residual stream.
    intermediate_size (`int`): hidden width of each expert's SwiGLU.
    num_hidden_layers (`int`): number of decoder layers.
    num_attention_heads (`int`): query heads per layer.
    num_key_value_heads (`int`): key/value heads (GQA); must divide `num_attention_heads`.
    head_dim (`int`): width of one head; defaults to `hidden_size // num_attention_heads`.
    num_local_experts (`int`): routed experts per MoE layer.
    num_experts_per_tok (`int`): experts each token is routed to (top-k).
    sliding_window (`int`): window of `"sliding_attention"` layers; a query sees itself and the `sliding_window - 1`
        keys before it (transformers' convention).
    visible_prefix_length (`int`): the first `p` tokens stay visible to every query of a sliding layer (an
        always-visible prefix, e.g. the system prompt). 0 disables it.
    layer_types (`list[str]`): `"sliding_attention"` or `"full_attention"` per layer; defaults to alternating,
        starting with sliding, as gpt-oss does.
    router_aux_loss_coef (`float`): weight of the load-balancing loss added to the LM loss when
        `output_router_logits=True`.
    swiglu_alpha, swiglu_limit (`float`): sigmoid gain and clamp of the experts' clamped SwiGLU (gpt-oss's).
    loss_chunk_size (`int`): 0 (default) computes the `labels` loss on the full logits, as transformers does; N > 0
        computes it N scored tokens at a time in training, so at most [N, vocab] logits exist, and returns no logits
        then (Liger's `skip_logits` convention).
    """

    model_type = "sinkmoe"
    # TRL's create_model_from_path reads `config.auto_map` for architectures outside the transformers namespace
    # (as this one is); an empty map sends it to AutoModelForCausalLM, where `import modeling_sinkmoe` registered
    # us. Read-only, since a class attribute is shared by every instance.
    auto_map = MappingProxyType({})
    keys_to_ignore_at_inference = ["past_key_values"]
    attribute_map = {"num_experts": "num_local_experts"}
    base_model_tp_plan = {
        "layers.*.self_attn.q_proj": "colwise",
        "layers.*.self_attn.k_proj": "colwise",
        "layers.*.self_attn.v_proj": "colwise",
        "layers.*.self_attn.o_proj": "rowwise",
    }

    vocab_size: int = 2048
    hidden_size: int = 256
    intermediate_size: int = 256
    num_hidden_layers: int = 4
    num_attention_heads: int = 8
    num_key_value_heads: int = 2
    head_dim: int | None = None
    num_local_experts: int = 4
    num_experts_per_tok: int = 2
    sliding_window: int = 128
    visible_prefix_length: int = 0
    layer_types: list[str] | None = None
    max_position_embeddings: int = 32768
    rope_parameters: dict | None = None
    rms_norm_eps: float = 1e-5
    initializer_range: float = 0.02
    attention_bias: bool = True
    attention_dropout: float = 0.0
    swiglu_alpha: float = 1.702
    swiglu_limit: float = 7.0
    router_aux_loss_coef: float = 0.001
    loss_chunk_size: int = 0
    output_router_logits: bool = False
    use_cache: bool = True
    tie_word_embeddings: bool = False
    pad_token_id: int | None = None
    bos_token_id: int | None = None
    eos_token_id: int | list[int] | None = None

    def __post_init__(self, **kwargs):
        if self.head_dim is None:
            self.head_dim = self.hidden_size // self.num_attention_heads
        if self.layer_types is None:
            self.layer_types = [LAYER_TYPES[i % 2] for i in range(self.num_hidden_layers)]
        if self.rope_parameters is None:
            self.rope_parameters = {"rope_type": "default", "rope_theta": 150000.0}
        self._check()
        super().__post_init__(**kwargs)

    def _check(self):
        def fail(field, why):
            raise ValueError(f"SinkMoeConfig.{field}: {why}")

        unknown = sorted(set(self.layer_types) - set(LAYER_TYPES))
        if unknown:
            fail("layer_types", f"unknown entries {unknown}; each must be one of {list(LAYER_TYPES)}")
        if len(self.layer_types) != self.num_hidden_layers:
            fail("layer_types", f"has {len(self.layer_types)} entries for num_hidden_layers={self.num_hidden_layers}")
        if self.sliding_window <= 0:
            fail("sliding_window", f"must be > 0, got {self.sliding_window}")
        if self.visible_prefix_length < 0:
            fail("visible_prefix_length", f"must be >= 0, got {self.visible_prefix_length}")
        if not 0 < self.num_experts_per_tok <= self.num_local_experts:
            fail(
                "num_experts_per_tok",
                f"must be in [1, num_local_experts={self.num_local_experts}], got {self.num_experts_per_tok}",
            )
        if self.num_attention_heads % self.num_key_value_heads:
            fail(
                "num_key_value_heads",
                f"{self.num_key_value_heads} does not divide num_attention_heads={self.num_attention_heads}",
            )
        if self.loss_chunk_size < 0:
            fail("loss_chunk_size", f"must be >= 0 (0: full logits), got {self.loss_chunk_size}")
        if self.head_dim % 2:
            fail("head_dim", f"must be even for rotary embeddings, got {self.head_dim}")


__all__ = ["SinkMoeConfig"]
