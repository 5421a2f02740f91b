"""Generation that keeps each episode's KV cache across turns, computes a group's shared prompt once, and decodes
every prompt of a turn in one batch.

TRL's HF generate path re-reads every episode from its first token on every turn; with tau2's 7K-token policy prompt
that prefill is nearly all of a CPU rollout. `CachedGenerate` is a `GenerateFn` for the rollout worker. Per prompt
it finds the cached tokens that are the longest prefix of it (the episode's own cache from its last turn, or the
snapshot of a reset prompt that several prompts of this call share; a prompt nothing covers is prefilled alone). The
caches are copied, left-padded, into one batch cache, and the tokens each prompt lacks are prefilled there in a few
batched forwards, rows lacking similar numbers of tokens together: a row that lacks fewer re-reads its last cached
tokens to line up, so padding only ever precedes a row's keys. Then one transformers `generate` call decodes all
prompts together (the attention mask hides the padding, positions come from it), so a turn costs about as many
decode steps as its longest reply, not the sum of all replies. Rows whose caches are copies of one shared snapshot
are marked as such (`sink_flex.shared_prefix`), so that sink_flex reads those keys once per group at every step, not
once per row; other attention implementations ignore it. After the call each prompt's real keys are cut back out and
kept for its next turn. Caches of episodes that were not continued in a call are dropped; `max_cached_tokens` bounds
the rest (past it, an episode is prefilled again next turn). With `return_logprobs`, it also returns each sampled
token's logprob under the temperature-scaled logits (what TRL's training forward computes), so rollout and training
numerics can be compared.

Caches here are plain `DynamicCache` layers on every layer, sliding ones included (their masks still bound the
attention): a sliding-window layer forgets the keys that a row which finished early would need next turn. It is for
the unsharded HF path: under FSDP or DeepSpeed ZeRO-3 every forward is collective and ranks must make the same
calls, and vLLM caches prefixes itself, so the trainer uses TRL's batched generate there.
"""

from __future__ import annotations

import copy
import functools
import inspect
import itertools
from dataclasses import dataclass

import numpy as np
import torch
from transformers.cache_utils import DynamicCache, DynamicLayer

from modeling_sinkmoe.sink_flex import SharedPrefix, shared_prefix

KV = list[tuple[torch.Tensor, torch.Tensor]]  # per layer: keys and values `[1, heads, tokens, head_dim]`


@dataclass
class _Entry:
    ids: list[int]  # the tokens the cache holds, in order
    kv: KV
    # (snapshot id, n): the first n cached keys and values are copies of that shared snapshot's, bit for bit
    source: tuple[int, int] | None = None


class _GrowingLayer(DynamicLayer):
    """A `DynamicLayer` that writes new keys into spare room instead of concatenating. transformers' layer copies the
    whole cache at every decode step (`torch.cat`); at 16 rows x 8K tokens that copy was a third of a CPU rollout.
    `reserve` extra slots are allocated whenever it grows; anything that replaces `keys` (crop, batch select) just
    makes the next update allocate again."""

    def __init__(self, reserve: int = 0):
        super().__init__()
        self.reserve, self._buffers, self._view = reserve, None, None

    def update(self, key_states: torch.Tensor, value_states: torch.Tensor, *args, **kwargs):
        if not self.is_initialized:
            self.lazy_initialization(key_states, value_states)
        n, m = self.get_seq_length(), key_states.shape[-2]
        if self.keys is not self._view or n + m > self._buffers[0].shape[-2]:
            self._hold(*(self._grown(old, new, n, n + m + self.reserve)
                         for old, new in ((self.keys, key_states), (self.values, value_states))), n)
        keys, values = self._buffers
        keys[..., n : n + m, :], values[..., n : n + m, :] = key_states, value_states
        self._hold(keys, values, n + m)
        return self.keys, self.values

    def crop(self, tokens_to_remove: int) -> None:
        """transformers' `crop` (a negative count of tokens to drop), keeping the buffers: the next update writes
        into the freed slots instead of reallocating (its own crop leaves a slice that the next update copies)."""
        ours = self._buffers is not None and self.keys is self._view  # not after a batch select replaced them
        super().crop(tokens_to_remove)
        if ours:
            self._hold(*self._buffers, self.get_seq_length())

    @classmethod
    def holding(cls, keys: torch.Tensor, values: torch.Tensor, n: int, reserve: int) -> _GrowingLayer:
        """A layer whose cache is the first `n` slots of these buffers; the rest is room to grow into."""
        layer = cls(reserve)
        layer.lazy_initialization(keys, values)
        layer._hold(keys, values, n)
        return layer

    def _hold(self, keys: torch.Tensor, values: torch.Tensor, n: int) -> None:
        self._buffers = keys, values
        self.keys, self.values = self._view, _ = keys[..., :n, :], values[..., :n, :]

    @staticmethod
    def _grown(old: torch.Tensor, new: torch.Tensor, n: int, capacity: int) -> torch.Tensor:
        buffer = new.new_zeros(*new.shape[:2], capacity, new.shape[-1])
        if n:
            buffer[..., :n, :] = old
        return buffer


def _cache(reserve: int = 0, buffers: KV = (), n: int = 0) -> DynamicCache:
    """A cache of growing layers; with `buffers`, layer i holds the first `n` slots of `buffers[i]` (no copy)."""
    cache = DynamicCache()
    cache.layer_class_to_replicate = functools.partial(_GrowingLayer, reserve)
    cache.layers += [_GrowingLayer.holding(k, v, n, reserve) for k, v in buffers]
    return cache


class CachedGenerate:
    """`__call__(prompts) -> (sampled ids per prompt, logprobs or None)`; `model_context()` yields the model."""

    # A forward's fixed cost in prefilled row-tokens (`_prefill_runs`): the warm start at 8K cached keys took
    # 2.7-5.4 ms for a one-token forward of 1-8 rows and about 0.05 ms more per row and token.
    PREFILL_CALL_TOKENS = 64

    def __init__(self, model_context, generation_config, eos_token_ids: list[int], max_cached_tokens: int = 1 << 20,
                 batched=None, min_prompt_tokens: int = 0, return_logprobs: bool = False):
        self.model_context = model_context
        self.generation_config = copy.deepcopy(generation_config)  # TRL's own stays as it is
        self.generation_config.return_dict_in_generate, self.generation_config.use_cache = True, True
        self.return_logprobs = return_logprobs
        self.generation_config.output_logits = return_logprobs  # raw logits, before any logits processor
        self.eos_token_ids, self.max_cached_tokens = list(eos_token_ids), max_cached_tokens
        # Short prompts: one batched generate (no cache) beats prefilling them one at a time.
        self.batched, self.min_prompt_tokens = batched, min_prompt_tokens
        self.entries: list[_Entry] = []
        self.processed_tokens = 0  # real tokens the model read (prefill + decode), for benchmarks and tests
        self.calls = 0
        self._snapshot_ids = itertools.count()

    def reset(self) -> None:
        """Forget every cache (the weights changed, or a new batch of episodes starts)."""
        self.entries = []

    def __call__(self, prompts: list[list[int]]) -> tuple[list[list[int]], list[list[float]] | None]:
        self.calls += 1
        if self.batched is not None and max(map(len, prompts)) < self.min_prompt_tokens:
            self.entries = []
            return self.batched(prompts)
        if min(map(len, prompts)) < 1:
            raise ValueError("CachedGenerate got an empty prompt")
        with self.model_context() as model, torch.no_grad():
            shared = self._shared_snapshots(model, prompts)
            bases = [self._longest_prefix(p, shared) or self._longest_prefix(p, self.entries) for p in prompts]
            # a prompt no cache covers is prefilled alone (its thousands of tokens would pad everyone else's)
            bases = [base or (None if len(p) < 2 else _Entry(p[:-1], self._prefill(model, p)))
                     for p, base in zip(prompts, bases, strict=True)]
            # rows sorted by the tokens they lack, so that the prefill runs below are contiguous rows
            order = sorted(range(len(prompts)), key=lambda i: len(bases[i].ids) - len(prompts[i]) if bases[i] else 0)
            sorted_prompts = [prompts[i] for i in order]
            stacked, pads, sources = self._stack(model, sorted_prompts, [bases[i] for i in order])
            replies, logprobs, kvs = self._decode(model, sorted_prompts, stacked, pads, sources)
        unsort = sorted(range(len(order)), key=order.__getitem__)
        replies, kvs, sources = ([xs[j] for j in unsort] for xs in (replies, kvs, sources))
        logprobs = [logprobs[j] for j in unsort] if self.return_logprobs else None
        kept, total = [], 0
        for prompt, reply, kv, source in zip(prompts, replies, kvs, sources, strict=True):
            ids = (prompt + reply)[:-1]  # generate never feeds its last sampled token
            if total + len(ids) <= self.max_cached_tokens:
                kept.append(_Entry(ids, kv, source))
                total += len(ids)
        self.entries = kept  # episodes that ended (not continued in this call) give their caches back
        return replies, logprobs

    def _prefill(self, model, prompt: list[int]) -> KV:
        """Keys and values of `prompt[:-1]`, from scratch, alone (no padding)."""
        cache = _cache(0)
        device = next(model.parameters()).device
        model(input_ids=torch.tensor([prompt[:-1]], device=device), cache=cache, use_cache=True,
              **self._one_logit(model))
        self.processed_tokens += len(prompt) - 1
        return [(layer.keys, layer.values) for layer in cache.layers]

    def _stack(self, model, prompts: list[list[int]], bases: list[_Entry | None]):
        """One left-padded batch cache of every prompt but its last token, in `prompts`' order (sorted by the
        tokens each lacks, most first), with room for the replies.

        Each prompt's cached tokens are copied in, and the tokens they lack are prefilled in the batch cache itself,
        a run of rows per forward (`_prefill_runs`). The rows of a run line up their last S tokens (S its longest
        gap): a row that lacks fewer re-reads some of its cached tokens instead of padding them, so that padding
        only ever precedes a row's keys. Returns (cache, left pads, sources: where a row's first keys came from).
        """
        cached = [len(p) - 1 for p in prompts]
        width = max(cached)
        pads = [width - n for n in cached]
        gaps = [n - (len(base.ids) if base else 0) for n, base in zip(cached, bases, strict=True)]
        reserve = self.generation_config.max_new_tokens or 0
        like = next((base.kv for base in bases if base is not None), None)
        buffers = [tuple(t.new_zeros(len(prompts), t.shape[1], width + reserve, t.shape[3]) for t in layer)
                   for layer in like or []]  # rows without a cache (one-token prompts) are all padding
        sources = []
        for r0, r1 in _prefill_runs(gaps, self.PREFILL_CALL_TOKENS):
            run = max(gaps[r0:r1])  # queries of this run: the last `run` slots before `width`
            for i in range(r0, r1):
                keep, base = max(cached[i] - run, 0), bases[i]
                if keep:
                    for (keys, values), (k, v) in zip(buffers, base.kv, strict=True):
                        keys[i, :, pads[i] : pads[i] + keep] = k[0, :, :keep]
                        values[i, :, pads[i] : pads[i] + keep] = v[0, :, :keep]
                # a row re-reading part of a shared snapshot's copy no longer holds it bit for bit
                sources.append(base.source if base and base.source and base.source[1] <= keep else None)
            if run:
                self._prefill_run(model, prompts[r0:r1], run, [(k[r0:r1], v[r0:r1]) for k, v in buffers], width)
        return _cache(reserve, buffers, width), pads, sources

    def _prefill_run(self, model, prompts: list[list[int]], run: int, buffers: KV, width: int) -> None:
        """Prefill slots `[width - run, width)` of these rows (each left-padded to `width` cached tokens), writing
        their keys into `buffers` (views of the batch cache's rows) in place."""
        device = next(model.parameters()).device
        cached = [len(p) - 1 for p in prompts]
        ids = np.full((len(prompts), run), self._pad_id(), dtype=np.int64)
        for row, (prompt, n) in enumerate(zip(prompts, cached, strict=True)):
            tokens = prompt[max(n - run, 0) : n]
            ids[row, run - len(tokens) :] = tokens
        starts = torch.tensor([n - run for n in cached])
        position_ids = (starts[:, None] + torch.arange(run)[None]).clamp_(min=0).to(device)
        attention_mask = (torch.arange(width)[None] >= width - torch.tensor(cached)[:, None]).long().to(device)
        model(input_ids=torch.from_numpy(ids).to(device), attention_mask=attention_mask, position_ids=position_ids,
              cache=_cache(0, buffers, width - run), use_cache=True, **self._one_logit(model))
        self.processed_tokens += sum(min(run, n) for n in cached)

    def _pad_id(self) -> int:
        pad_id = self.generation_config.pad_token_id
        return self.eos_token_ids[0] if pad_id is None else pad_id

    def _decode(self, model, prompts: list[list[int]], stacked: DynamicCache, pads: list[int],
                sources: list[tuple[int, int] | None]):
        """One `generate` over all prompts on their stacked cache (`_stack`); each row's caches cut back out.
        Rows whose caches start with copies of one snapshot are told to the attention (`sink_flex.shared_prefix`),
        which then reads those keys once per group instead of once per row."""
        device = next(model.parameters()).device
        width = max(len(p) for p in prompts) - 1
        pad_id = self._pad_id()
        # filled through numpy: torch.tensor on a batch of 8K-token lists took 0.3 s a call
        ids = np.full((len(prompts), width + 1), pad_id, dtype=np.int64)
        for row, (prompt, pad) in enumerate(zip(prompts, pads, strict=True)):
            ids[row, pad:] = prompt
        input_ids = torch.from_numpy(ids).to(device)
        attention_mask = (torch.arange(width + 1)[None] >= torch.tensor(pads)[:, None]).long().to(device)
        with shared_prefix(_layout(sources, pads, device)):
            out = model.generate(input_ids, attention_mask=attention_mask, cache=stacked,
                                 generation_config=self.generation_config)
        replies, logprobs, row_kvs = [], [], []
        layers = [(layer.keys, layer.values) for layer in out.cache.layers]
        for i, pad in enumerate(pads):
            reply = out.sequences[i, width + 1 :].tolist()
            end = next((j for j, t in enumerate(reply) if t in self.eos_token_ids), None)
            reply = reply if end is None else reply[: end + 1]
            self.processed_tokens += len(reply)  # the last prompt token, and every reply token but the last
            replies.append(reply)
            # Views into the batch's buffers (no copy): they live until no kept entry of this turn needs them.
            row_kvs.append([(k[i : i + 1, :, pad : width + len(reply)], v[i : i + 1, :, pad : width + len(reply)])
                            for k, v in layers])
            if self.return_logprobs:
                temperature = self.generation_config.temperature or 1.0
                logits = torch.stack([step[i] for step in out.logits[: len(reply)]]).float() / temperature
                chosen = torch.tensor(reply, device=logits.device)[:, None]
                logprobs.append(logits.log_softmax(-1).gather(-1, chosen)[:, 0].tolist())
        return replies, logprobs, row_kvs

    def _shared_snapshots(self, model, prompts: list[list[int]]) -> list[_Entry]:
        """Caches of the reset prompts that two or more prompts of this call start with and no entry covers yet."""
        counts: dict[tuple[int, ...], int] = {}
        for prompt in prompts:
            if self._longest_prefix(prompt, self.entries) is None:
                counts[tuple(prompt)] = counts.get(tuple(prompt), 0) + 1
        snapshots = []
        for prompt, n in counts.items():
            if n >= 2 and len(prompt) >= 2:
                source = (next(self._snapshot_ids), len(prompt) - 1)
                snapshots.append(_Entry(list(prompt[:-1]), self._prefill(model, list(prompt)), source))
        return snapshots

    @staticmethod
    def _one_logit(model) -> dict:
        """A prefill needs no logits; models that can skip the LM head on the prompt (vocab x tokens) are told so."""
        forward = getattr(model, "get_base_model", lambda: model)().forward
        return {"logits_to_keep": 1} if "logits_to_keep" in inspect.signature(forward).parameters else {}

    @staticmethod
    def _longest_prefix(prompt: list[int], entries: list[_Entry]) -> _Entry | None:
        best = None
        for e in entries:
            n = len(e.ids)
            # the last token first: episodes of a group share thousands of leading tokens, and a whole-list compare
            # per entry and prompt was a tenth of a 96-episode rollout
            if (0 < n < len(prompt) and (best is None or n > len(best.ids)) and prompt[n - 1] == e.ids[-1]
                    and prompt[:n] == e.ids):
                best = e
        return best


def _prefill_runs(gaps: list[int], call_tokens: int) -> list[tuple[int, int]]:
    """Rows `[r0, r1)` to prefill in one forward each, given the tokens each row lacks (sorted, most first), for the
    fewest tokens read: a forward costs `call_tokens` plus its rows times its longest gap, as a row that lacks fewer
    re-reads cached tokens to line up with the longest. Rows lacking nothing form the last run (no forward)."""
    n = len(gaps)
    cost, cut = [0] + [float("inf")] * n, [0] * (n + 1)
    for r1 in range(1, n + 1):  # cost[r1]: the best split of the first r1 rows, its last run starting at cut[r1]
        for r0 in range(r1):
            c = cost[r0] + (call_tokens + (r1 - r0) * gaps[r0] if gaps[r0] else 0)
            if c < cost[r1]:
                cost[r1], cut[r1] = c, r0
    runs, r1 = [], n
    while r1:
        runs.append((cut[r1], r1))
        r1 = cut[r1]
    return runs[::-1]


def _layout(sources: list[tuple[int, int] | None], pads: list[int], device) -> SharedPrefix | None:
    """The stacked cache's shared spans: rows whose first keys are copies of one snapshot's (two rows or more)."""
    members: dict[tuple[int, int], list[int]] = {}
    for row, source in enumerate(sources):
        if source is not None:
            members.setdefault(source, []).append(row)
    own_start = torch.tensor(pads, dtype=torch.long, device=device)
    groups = []
    for (_, n), rows in members.items():
        if len(rows) >= 2:
            own_start[rows] += n
            groups.append((torch.tensor(rows, device=device), rows[0], pads[rows[0]], pads[rows[0]] + n))
    return SharedPrefix(tuple(groups), own_start) if groups else None
