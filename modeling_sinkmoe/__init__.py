"""SinkMoe: a small gpt-oss-like MoE causal-LM family, and the `sink_flex` attention backend.

Importing this package registers the `sinkmoe` model type with the Auto classes, the `sink_flex` attention
backend with transformers' AttentionInterface / AttentionMaskInterface and the `grouped_mm_recompute` experts
implementation with its ExpertsInterface, for any model.
"""

from transformers import AutoConfig, AutoModel, AutoModelForCausalLM

# Imported for what they register: experts_implementation="grouped_mm_recompute", attn_implementation="sink_flex".
from . import experts, sink_flex  # noqa: F401
from .configuration_sinkmoe import SinkMoeConfig
from .modeling_sinkmoe import SinkMoeForCausalLM, SinkMoeModel, SinkMoePreTrainedModel

AutoConfig.register("sinkmoe", SinkMoeConfig, exist_ok=True)
AutoModel.register(SinkMoeConfig, SinkMoeModel, exist_ok=True)
AutoModelForCausalLM.register(SinkMoeConfig, SinkMoeForCausalLM, exist_ok=True)

__all__ = ["SinkMoeConfig", "SinkMoeForCausalLM", "SinkMoeModel", "SinkMoePreTrainedModel"]
