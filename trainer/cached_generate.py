"""Generation that keeps each episode's KV cache across turns and computes a group's shared prompt once.

TRL's HF generate path re-reads every episode from its first token on every turn; with tau2's 7K-token policy
prompt that prefill is nearly all of a CPU rollout. `CachedGenerate` is a `GenerateFn` for the rollout worker: per
prompt it finds the cache whose tokens are the longest prefix of it (the episode's own cache from its last turn, or
the snapshot of a reset prompt that several prompts of this call share), and hands it to transformers' `generate`,
which then processes only the tokens after it. Prompts run one at a time (batch 1), so no padding enters any
cache and the tokens are the ones a cacheless run would give (greedy: identical; tests check it). Caches of
episodes that were not continued in a call are dropped; `max_cached_tokens` bounds the rest (past it, an episode
is simply prefilled again next turn). With `return_logprobs`, it also returns each sampled token's logprob under
the temperature-scaled logits (what TRL's training forward computes), so rollout and training numerics can be compared.

It is for the unsharded HF path: under FSDP or DeepSpeed ZeRO-3 every forward is collective and ranks must make
the same calls, and vLLM caches prefixes itself, so the trainer uses TRL's batched generate there.
"""

from __future__ import annotations

import copy
from collections import Counter
from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class _Entry:
    ids: list[int]  # the tokens the cache holds, in order
    cache: Any


class CachedGenerate:
    """`__call__(prompts) -> (sampled ids per prompt, None)`; `model_context()` yields the model to generate with."""

    def __init__(self, model_context, generation_config, eos_token_ids: list[int], max_cached_tokens: int = 1 << 20,
                 batched=None, min_prompt_tokens: int = 0, return_logprobs: bool = False):
        self.model_context = model_context
        self.generation_config = copy.deepcopy(generation_config)  # TRL's own stays as it is
        self.generation_config.return_dict_in_generate, self.generation_config.use_cache = True, True
        self.return_logprobs = return_logprobs
        self.generation_config.output_logits = return_logprobs  # raw logits, before any logits processor
        self.eos_token_ids, self.max_cached_tokens = list(eos_token_ids), max_cached_tokens
        # Short prompts: one batched generate (no cache) beats batch-1 calls whose decode cannot be shared.
        self.batched, self.min_prompt_tokens = batched, min_prompt_tokens
        self.entries: list[_Entry] = []
        self.processed_tokens = 0  # tokens the model read (prefill + decode), for benchmarks and tests
        self.calls = 0

    def reset(self) -> None:
        """Forget every cache (the weights changed, or a new batch of episodes starts)."""
        self.entries = []

    def __call__(self, prompts: list[list[int]]) -> tuple[list[list[int]], list[list[float]] | None]:
        self.calls += 1
        if self.batched is not None and max(map(len, prompts)) < self.min_prompt_tokens:
            self.entries = []
            return self.batched(prompts)
        kept: list[_Entry] = []
        replies, logprobs = [], []
        with self.model_context() as model, torch.no_grad():
            shared = self._shared_snapshots(model, prompts)
            bases = [self._longest_prefix(p, shared) or self._longest_prefix(p, self.entries) for p in prompts]
            users = Counter(id(b) for b in bases if b is not None)
            for prompt, base in zip(prompts, bases, strict=True):
                cache = None
                if base is not None:  # generate extends a cache in place: the last prompt to use one moves it
                    users[id(base)] -= 1
                    cache = base.cache if users[id(base)] == 0 else copy.deepcopy(base.cache)
                reply, cache, reply_logprobs = self._generate(model, prompt, cache, 0 if base is None else len(base.ids))
                replies.append(reply)
                logprobs.append(reply_logprobs)
                cached, sequence = cache.get_seq_length(), prompt + reply
                if cached <= len(sequence) and sum(len(e.ids) for e in kept) + cached <= self.max_cached_tokens:
                    kept.append(_Entry(sequence[:cached], cache))
        self.entries = kept  # episodes that ended (not continued in this call) give their caches back
        return replies, (logprobs if self.return_logprobs else None)

    def _generate(self, model, prompt: list[int], cache, cached: int) -> tuple[list[int], Any, list[float] | None]:
        device = next(model.parameters()).device
        input_ids = torch.tensor([prompt], device=device)
        kwargs = {"cache": cache} if cache is not None else {}
        out = model.generate(input_ids, attention_mask=torch.ones_like(input_ids), generation_config=self.generation_config,
                             **kwargs)
        reply = out.sequences[0, len(prompt) :].tolist()
        self.processed_tokens += len(prompt) - cached + max(len(reply) - 1, 0)
        end = next((i for i, t in enumerate(reply) if t in self.eos_token_ids), None)
        reply = reply if end is None else reply[: end + 1]
        logprobs = None
        if self.return_logprobs:
            temperature = self.generation_config.temperature or 1.0
            logits = torch.cat(out.logits[: len(reply)]).float() / temperature
            logprobs = logits.log_softmax(-1).gather(-1, torch.tensor(reply, device=logits.device)[:, None])[:, 0].tolist()
        return reply, out.cache, logprobs

    def _shared_snapshots(self, model, prompts: list[list[int]]) -> list[_Entry]:
        """Caches of the reset prompts that two or more prompts of this call start with and no entry covers yet."""
        counts: dict[tuple[int, ...], int] = {}
        for prompt in prompts:
            if self._longest_prefix(prompt, self.entries) is None:
                counts[tuple(prompt)] = counts.get(tuple(prompt), 0) + 1
        snapshots = []
        device = next(model.parameters()).device
        for prompt, n in counts.items():
            if n < 2 or len(prompt) < 2:
                continue
            ids = list(prompt[:-1])  # generate feeds the last prompt token itself
            out = model(input_ids=torch.tensor([ids], device=device), use_cache=True)
            self.processed_tokens += len(ids)
            snapshots.append(_Entry(ids, out.cache))
        return snapshots

    @staticmethod
    def _longest_prefix(prompt: list[int], entries: list[_Entry]) -> _Entry | None:
        best = None
        for e in entries:
            n = len(e.ids)
            if n < len(prompt) and (best is None or n > len(best.ids)) and prompt[:n] == e.ids:
                best = e
        return best
