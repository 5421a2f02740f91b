"""`PackedSFTTrainer`: TRL's `SFTTrainer` whose training forward runs on packed, prefix-shared rows, as the GRPO update.

Every retail episode starts with the same ~7K-token policy prompt, so a batch of B episodes padded to [B, T] spends
most of its forward and backward on B copies of one prefix. Laid out as a prefix tree in one row
(`trainer/packing.py`), the prefix is computed once; the loss is TRL's, token for token (a test compares them). It
leaves datasets, collation, logging and evaluation to `SFTTrainer`.
"""

from __future__ import annotations

from trl import SFTTrainer

from trainer import adapter
from trainer.packing import UpdatePacker


class PackedSFTTrainer(adapter.SFTHooks, SFTTrainer):
    """`SFTTrainer(...)` plus `max_packed_tokens` (token budget of one packed row; None: the largest prefix tree) and
    `share_prefixes` (lay episodes that share a prefix out as one tree where the attention takes it: sink_flex).
    A model whose attention has no exact packed path, or fails the packer's one-time probe, trains padded, with one
    log line."""

    def __init__(self, *args, max_packed_tokens: int | None = None, share_prefixes: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.update_packer = UpdatePacker(max_packed_tokens, share_prefixes)
        adapter.fit_lm_head_tile(self.model, self.accelerator.device)
