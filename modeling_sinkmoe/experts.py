"""`experts_implementation="grouped_mm_recompute"`: transformers' `grouped_mm` experts, their intermediates
recomputed in backward instead of saved.

A routed-expert layer saves, per token and top-k slot, the gathered hidden state, the gate/up projection, every step of
the (clamped) SwiGLU and the down projection: at 8K tokens in gpt-oss-small that is ~176 MB a layer, more than its
attention. This implementation saves only the layer's inputs and runs the experts' forward once more in backward
(`torch.utils.checkpoint`, non-reentrant), in pieces of `TOKENS_PER_PIECE` tokens, so that backward holds one piece's
intermediates at a time rather than the whole sequence's. It is registered in transformers' ExpertsInterface, so it
serves any model whose experts class uses `@use_experts_implementation` (gpt-oss, Qwen3-MoE, Mixtral, SinkMoe); with
no gradient it is plain `grouped_mm`. Expert parallelism is left to `grouped_mm` itself. Under activation checkpointing
of the decoder layers (the GRPO trainer's default) the experts then run three times a step: forward, the layer's
recompute and their own. The piece size was measured on CPU only; on a GPU, fewer rows per expert may cost
`grouped_mm` throughput.
"""

import torch
from torch.utils.checkpoint import checkpoint
from transformers.integrations.moe import ALL_EXPERTS_FUNCTIONS, grouped_mm_experts_forward

NAME = "grouped_mm_recompute"
# Tokens are routed independently, so pieces of a sequence give the same outputs. The piece bounds backward's peak:
# in memory_benchmark.py's GRPO step of gpt-oss-small on 2 x 8K tokens (one run each, the piece size patched, a
# loaded machine), 2048-token pieces took the peak from 0.91 to 0.65 GB, and 1024-token pieces saved nothing more.
TOKENS_PER_PIECE = 2048


def grouped_mm_recompute_experts_forward(self, hidden_states: torch.Tensor, top_k_index: torch.Tensor,
                                         top_k_weights: torch.Tensor) -> torch.Tensor:
    if not torch.is_grad_enabled():
        return grouped_mm_experts_forward(self, hidden_states, top_k_index, top_k_weights)
    # No random op runs inside the experts, so the RNG state need not be replayed.
    pieces = [checkpoint(grouped_mm_experts_forward, self, *piece, use_reentrant=False, preserve_rng_state=False)
              for piece in zip(*(t.split(TOKENS_PER_PIECE) for t in (hidden_states, top_k_index, top_k_weights)),
                               strict=True)]
    return pieces[0] if len(pieces) == 1 else torch.cat(pieces)


ALL_EXPERTS_FUNCTIONS.register(NAME, grouped_mm_recompute_experts_forward)
