"""Padding-free GRPO updates: the policy, old and reference logprob passes run on rows of whole episodes.

TRL scores a `[B, P + C]` batch (prompts left-padded to the longest prompt, completions right-padded to the longest
completion), so a batch that mixes 1K- and 8K-token episodes spends most of its update on padding. Here each
episode's real tokens (its contiguous `attention_mask` run) are concatenated into rows of at most a token budget
(first-fit decreasing), with position ids restarting at 0 per episode and no attention mask. transformers then
derives a document mask from the positions (`find_packed_sequence_indices`): causal, sliding window and sink_flex's
visible prefix per document, no attention across documents. Each row runs through the model's TRL fused LM head
(temperature included) on its own, and the per-token logprobs (and entropies) are scattered back into TRL's
`[B, C]` completion layout, with TRL's zeros where it scores nothing, so TRL's loss is unchanged.

Labels: a token is scored where TRL scores it (completion columns), except the first token of a document, which
has no previous token in its document (TRL scores it only for an episode with an empty prompt, from a padding
token; episodes always have a prompt). The MoE load-balancing loss, when TRL asks for it, is computed over the
router logits of all rows together, which are exactly the real tokens TRL's attention-masked version counts.

Where packing is exact: attention implementations that turn restarting positions into a document mask or varlen
kernels (`PACKED_ATTENTION`), confirmed once per model by a probe (a row holding a document and a two-episode
prefix tree must give every episode the logprobs it has alone). Anything else keeps TRL's padded forward, with one log line. Every process makes the
same number of forward calls (rows are topped up with 2-token dummy rows that score nothing), since FSDP/ZeRO-3
forwards are collective and DDP broadcasts buffers in forward.

On CPU the backward hands glibc's free heap pages back to the OS at each decoder layer of each row
(`heap_released_in_backward`), without which a row's freed mid-size activations stay resident.

Shared prefixes: with an attention that takes a prefix-tree mask (`TREE_ATTENTION`: sink_flex), episodes that
share a prefix (a group's reset prompt; in tau2, every task's policy prompt) are laid out as one prefix tree
(`lay_out`): the shared tokens appear once, each branch continues with the positions its episode has, and the mask
(`modeling_sinkmoe.sink_flex.masks.prefix_tree_mask`) lets every token see exactly its own episode's earlier tokens. A node
with several continuations hands its last token to each child, so that each child's first output scores that
child's next token. The load-balancing loss weights each token by the number of episodes through it.

This module plans rows, builds their masks and moves tensors (`PackedForward` calls the model on a row); the call into
TRL's fused LM head is `trainer.adapter.packed_forward`'s.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from transformers.modeling_layers import GradientCheckpointingLayer
from transformers.models.mixtral.modeling_mixtral import load_balancing_loss_func

from modeling_sinkmoe.sink_flex import prefix_tree_block_mask, real_spans, visible_prefix_length

logger = logging.getLogger(__name__)

IGNORE = -100
# Attention implementations with an exact packed path in transformers 5 (document mask from position ids, or
# flash varlen) plus ours; the probe still checks each model.
PACKED_ATTENTION = frozenset(
    {"sink_flex", "eager", "sdpa", "flex_attention", "flash_attention_2", "flash_attention_3"}
)
# Attention implementations that take the prefix-tree BlockMask (shared prefixes computed once); the probe checks it.
TREE_ATTENTION = frozenset({"sink_flex"})
MIN_SHARED_TOKENS = 2  # episodes sharing at least this many leading tokens go into one prefix tree
PROBE_TOKENS = 16  # per probe document (at least a sliding window more, so the probe crosses the window)
# Rows whose [tokens, hidden] fp32 activations reach this size hand free heap pages back in the backward (see
# `heap_released_in_backward`); below it the activations are small and re-faulting the released pages costs more
# (measured: 2K-token rows of gpt-oss-small, hidden 256, 2 MiB: +13% time for -0.15 GB; 4K rows: no time cost).
RELEASE_MIN_BYTES = 4 << 20
PROBE_TOLERANCE = {True: 1e-4, False: 5e-2}  # max |logprob difference|, fp32 vs reduced precision


@functools.cache
def _malloc_trim():
    libc = ctypes.util.find_library("c")
    return getattr(ctypes.CDLL(libc), "malloc_trim", None) if libc else None


def release_free_heap(*_) -> None:
    """Hand the allocator's free heap pages back to the OS (glibc's `malloc_trim`; a no-op elsewhere). Takes and
    ignores hook arguments."""
    if (trim := _malloc_trim()) is not None:
        trim(0)


@contextlib.contextmanager
def heap_released_in_backward(model: torch.nn.Module):
    """While active, each decoder layer (transformers' `GradientCheckpointingLayer`) that runs with grad gets a hook
    on its output that hands free heap pages back to the OS when the backward reaches the layer. For CPU rows of
    at least `RELEASE_MIN_BYTES` of activations.

    Why: glibc raises its mmap threshold (up to 32 MiB) as large blocks are freed, so afterwards a row's mid-size
    activations (8-16 MiB at 8-16K tokens) come from the heap, and the freed ones stay resident between the
    long-lived ones (TRL's padded batch has fewer, larger, mmapped blocks). Measured back to back (gpt-oss-small,
    one GRPO step of an 8K-token episode pair, activation checkpointing): peak RSS 1.21-1.22 GB / 18.8-19.4 s
    without, 0.76-0.80 GB / 19.6-23.4 s with this; also releasing before each layer's forward: 0.66-0.69 GB /
    22.2-22.6 s, not worth its time. TRL's padded step: 1.26 GB.
    """

    def on_output(module, args, output):
        out = output[0] if isinstance(output, tuple) else output
        if isinstance(out, torch.Tensor) and out.requires_grad:
            out.register_hook(release_free_heap)

    layers = [m for m in model.modules() if isinstance(m, GradientCheckpointingLayer)]
    handles = [m.register_forward_hook(on_output) for m in layers]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def plan_rows(lengths: Sequence[int], budget: int) -> list[list[int]]:
    """Sample indices per row, first-fit decreasing: each row holds at most `budget` tokens, except that an episode
    longer than the budget gets a row of its own. Zero-length samples are left out. Deterministic (ties by index)."""
    if budget < 1:
        raise ValueError(f"the packing budget must be >= 1 token, got {budget}")
    rows: list[list[int]] = []
    room: list[int] = []
    for i in sorted((i for i, n in enumerate(lengths) if n > 0), key=lambda i: (-lengths[i], i)):
        fits = next((r for r, free in enumerate(room) if lengths[i] <= free), None)
        if fits is None:
            rows.append([i])
            room.append(budget - lengths[i])  # negative for an oversized episode: nothing joins it
        else:
            rows[fits].append(i)
            room[fits] -= lengths[i]
    return rows


@dataclass
class Unit:
    """Episodes laid out as a prefix tree, depth first: tokens they share appear once (see :func:`lay_out`)."""

    members: list[int]  # episode indices, in layout (depth-first) order
    ids: torch.Tensor  # [n]
    position: torch.Tensor  # [n] each token's position in its episodes
    reach: torch.Tensor  # [n] end (exclusive, unit-local) of the token's node and subtree: who may attend to it
    weight: torch.Tensor  # [n] the number of episodes through each token
    paths: dict[int, torch.Tensor]  # episode -> unit-local index of each of its tokens

    def __len__(self) -> int:
        return self.ids.shape[0]


def common_prefix(a: torch.Tensor, b: torch.Tensor) -> int:
    n = min(a.shape[0], b.shape[0])
    differ = (a[:n] != b[:n]).nonzero()
    return int(differ[0, 0]) if differ.numel() else n


def lay_out(seqs: Sequence[torch.Tensor], members: Sequence[int], lcp) -> Unit:
    """One prefix tree of `members` (`lcp(i, j)`: common prefix length, `lcp(i, i)` = length), depth first.

    A node holds the tokens its episodes share; where they part at token c, the node ends before token c - 1
    and every child starts with its own copy of token c - 1, whose output scores the child's token c (one output
    position scores one label). An episode that ends at c has its last token in the first child's copy.
    """
    segments: list[list] = []  # [source episode, first token, end token, weight, subtree end] in layout order
    path: dict[int, list[tuple[int, int, int]]] = {m: [] for m in members}  # (first token, end token, layout start)
    extra: list[tuple[int, int]] = []  # (layout index, weight) of ended episodes' last tokens
    order: list[int] = []
    size = 0

    def node(group: list[int], start: int) -> None:
        nonlocal size
        common = min(lcp(group[0], m) for m in group)
        going = [m for m in group if lcp(m, m) > common]
        end = common - 1 if going else common
        segment = [group[0], start, end, len(group), None]
        segments.append(segment)
        for m in group:
            path[m].append((start, end, size))
        size += end - start
        if not going:
            order.extend(group)
        else:
            ended = [m for m in group if lcp(m, m) == common]
            parts: dict[int, list[int]] = {}
            for m in going:
                parts.setdefault(int(seqs[m][common]), []).append(m)
            for j, part in enumerate(parts.values()):
                if j == 0 and ended:
                    for m in ended:
                        path[m].append((common - 1, common, size))
                    extra.append((size, len(ended)))
                    order.extend(ended)
                node(part, common - 1)
        segment[4] = size

    node(list(members), 0)
    device = seqs[members[0]].device
    full = lambda n, v: torch.full((n,), v, dtype=torch.long, device=device)  # noqa: E731
    ids = torch.cat([seqs[m][a:b] for m, a, b, _, _ in segments])
    position = torch.cat([torch.arange(a, b, device=device) for _, a, b, _, _ in segments])
    reach = torch.cat([full(b - a, r) for _, a, b, _, r in segments])
    weight = torch.cat([full(b - a, w) for _, a, b, w, _ in segments])
    for index, w in extra:
        weight[index] += w
    paths = {m: torch.cat([torch.arange(o, o + b - a, device=device) for a, b, o in path[m]]) for m in members}
    return Unit(order, ids, position, reach, weight, paths)


def make_units(seqs: Sequence[torch.Tensor], share: bool) -> tuple[list[Unit], object]:
    """One unit per episode, or (`share`) one prefix tree per cluster of episodes sharing at least
    `MIN_SHARED_TOKENS` leading tokens with the cluster's first episode. Empty episodes are left out. Returns the
    units and the `lcp` function (cached) for re-laying parts of them out."""
    cache: dict[tuple[int, int], int] = {}

    def lcp(i: int, j: int) -> int:
        if i == j:
            return seqs[i].shape[0]
        key = (min(i, j), max(i, j))
        if key not in cache:
            cache[key] = common_prefix(seqs[i], seqs[j])
        return cache[key]

    clusters: list[list[int]] = []
    for i, seq in enumerate(seqs):
        if seq.shape[0] == 0:
            continue
        home = next((c for c in clusters if share and lcp(c[0], i) >= MIN_SHARED_TOKENS), None)
        if home is None:
            clusters.append([i])
        else:
            home.append(i)
    return [lay_out(seqs, c, lcp) for c in clusters], lcp


def split_units(units: list[Unit], seqs: Sequence[torch.Tensor], lcp, budget: int) -> list[Unit]:
    """Trees larger than `budget` are cut into consecutive (depth-first) groups of episodes that fit, each group
    its own tree (the shared prefix then appears once per group); a single episode over budget stays whole."""
    out = []
    for unit in units:
        if len(unit) <= budget or len(unit.members) == 1:
            out.append(unit)
            continue
        group = [unit.members[0]]
        for m in unit.members[1:]:
            if len(lay_out(seqs, [*group, m], lcp)) > budget:
                out.append(lay_out(seqs, group, lcp))
                group = [m]
            else:
                group.append(m)
        out.append(lay_out(seqs, group, lcp))
    return out


@dataclass
class Row:
    """One packed row: model inputs `[1, L]`, its prefix-tree mask data, and where its scored outputs go."""

    input_ids: torch.Tensor
    position_ids: torch.Tensor
    labels: torch.Tensor
    reach: torch.Tensor  # [L] see `Unit.reach`, row-local
    weight: torch.Tensor  # [L] episodes through each token (the load-balancing loss's token weights)
    src: torch.Tensor  # indices into the row's shifted outputs ([L - 1]: output t scores token t + 1)
    dst: torch.Tensor  # flat indices into TRL's [B * C] completion layout
    real: bool = True  # False for the dummy rows that even out forward calls across processes


def build_row(units: list[Unit], seqs: Sequence[torch.Tensor], starts: list[int], prompt_width: int,
              logits_to_keep: int) -> Row:
    """Concatenate `units`; each episode's token t (t >= 1, in a completion column `starts[i] + t`) is scored by
    the output at its token t - 1 on its own path."""
    src, dst, targets, reach, offset = [], [], [], [], 0
    for unit in units:
        reach.append(unit.reach + offset)
        for m in unit.members:
            t = torch.arange(1, seqs[m].shape[0], device=unit.ids.device)
            t = t[starts[m] + t >= prompt_width]
            src.append(unit.paths[m][t - 1] + offset)
            dst.append(m * logits_to_keep + starts[m] + t - prompt_width)
            targets.append(seqs[m][t])
        offset += len(unit)
    ids = torch.cat([u.ids for u in units])
    src, targets = torch.cat(src), torch.cat(targets)
    if not torch.equal(ids[src + 1], targets):  # the layout's invariant: an output's next token is its label
        raise RuntimeError("pack_updates: a packed row's labels do not follow its episodes (a layout bug)")
    labels = torch.full_like(ids, IGNORE)
    labels[src + 1] = targets
    position = torch.cat([u.position for u in units])
    weight = torch.cat([u.weight for u in units])
    return Row(ids[None], position[None], labels[None], torch.cat(reach), weight, src, torch.cat(dst))


def dummy_row(input_ids: torch.Tensor) -> Row:
    """Two tokens that score nothing: the forward call a process makes when it has fewer rows than another."""
    ids = input_ids[:1, :2] if input_ids.shape[1] >= 2 else input_ids[:1, :1].repeat(1, 2)
    empty = torch.zeros(0, dtype=torch.long, device=input_ids.device)
    position = torch.arange(2, device=ids.device)
    return Row(ids, position[None], torch.full_like(ids, IGNORE), torch.full_like(position, 2),
               torch.zeros_like(position), empty, empty, real=False)


def scatter(rows: list[Row], values: list[torch.Tensor], batch_size: int, logits_to_keep: int) -> torch.Tensor:
    """The rows' outputs (`[1, L - 1]` each) at their `[B, C]` places, 0 elsewhere (as TRL's fused head leaves
    unscored positions); a shared output goes to every episode it scores. Differentiable, and connected to every
    row's graph (dummy rows contribute 0)."""
    flat = values[0].new_zeros(batch_size * logits_to_keep)
    dst = torch.cat([row.dst for row in rows])
    flat = flat.index_put((dst,), torch.cat([v[0, row.src] for row, v in zip(rows, values, strict=True)]))
    if flat.requires_grad:  # dummy rows must reach the backward too (FSDP's per-forward backward hooks)
        dummies = [v.sum() for row, v in zip(rows, values, strict=True) if not row.real]
        if dummies:
            flat = flat + 0.0 * torch.stack(dummies).sum()
    return flat.view(batch_size, logits_to_keep)


def aux_loss(router_logits: list[tuple[torch.Tensor, ...]], weights: list[torch.Tensor], config) -> torch.Tensor:
    """The load-balancing loss over all rows' tokens (per layer, rows concatenated), each token weighted by the
    episodes through it: what TRL's fused head computes for one padded batch with its attention mask."""
    layers = tuple(torch.cat(per_layer) for per_layer in zip(*router_logits, strict=True))
    weight = torch.cat(weights)[None]
    return load_balancing_loss_func(layers, config.num_experts, config.num_experts_per_tok, weight)


@dataclass
class RowOutput:
    log_probs: torch.Tensor  # [1, L - 1]
    entropy: torch.Tensor | None
    router_logits: tuple[torch.Tensor, ...] | None


class PackedForward:
    """One packed row `[1, L]` through the model's fused LM head (`fused_head(row, **kwargs) -> (log_probs [1, L - 1],
    entropy)`, built by `trainer.adapter.packed_forward`): `RowOutput` with the router logits per layer when asked.
    With a prefix-tree attention (`tree`) the row's mask goes to the backbone as BlockMasks, one per layer type
    (which the model's mask builders pass through as prebuilt); otherwise the model gets position ids only and
    derives its document mask from them."""

    def __init__(self, causal_lm, fused_head, entropy: bool, router_logits: bool, fp32: bool, global_max):
        self.causal_lm, self.fused_head, self.entropy, self.router_logits = causal_lm, fused_head, entropy, router_logits
        self.fp32, self._global_max = fp32, global_max
        self.key, self.module = id(causal_lm), causal_lm
        self.config = causal_lm.config.get_text_config()
        self.attn_implementation = causal_lm.config._attn_implementation
        self.layer_types = self._layer_types(self.config)
        self.tree = self.attn_implementation in TREE_ATTENTION and self.layer_types is not None

    @staticmethod
    def _layer_types(config) -> set[str] | None:
        """The attention layer types a mask must be given for, or None when we cannot tell (a sliding window with
        no `layer_types`, or other kinds of layers): those models keep the position-derived document mask."""
        types = getattr(config, "layer_types", None)
        if types is None:
            return None if getattr(config, "sliding_window", None) else {"full_attention"}
        types = set(types)
        return types if types <= {"full_attention", "sliding_attention"} else None

    def masks(self, row: Row):
        """The row's prefix-tree BlockMask (models with full attention only) or one per layer type."""
        position = row.position_ids[0]
        built = {"full_attention": prefix_tree_block_mask(position, row.reach, None, 0)}
        if "sliding_attention" in self.layer_types:
            built["sliding_attention"] = prefix_tree_block_mask(position, row.reach, self.config.sliding_window,
                                                                visible_prefix_length(self.config))
            return built
        return built["full_attention"]

    def __call__(self, row: Row) -> RowOutput:
        captured, hooks = [], []
        backbone = self.causal_lm.base_model
        if self.router_logits:  # the fused head keeps only its own (per-row) aux loss; the packer needs the logits
            hooks.append(backbone.register_forward_hook(lambda module, args, out: captured.append(out.router_logits)))
        if self.tree:  # given to the backbone only: TRL's fused head would read a mask it is passed as padding
            masks = self.masks(row)
            hooks.append(backbone.register_forward_pre_hook(
                lambda module, args, kwargs: (args, {**kwargs, "attention_mask": masks}), with_kwargs=True))
        try:
            log_probs, entropy = self.fused_head(row, **({"output_router_logits": True} if self.router_logits else {}))
        finally:
            for hook in hooks:
                hook.remove()
        return RowOutput(log_probs, entropy if self.entropy else None, captured[-1] if captured else None)

    def global_max(self, values: list[int]) -> list[int]:
        """Element-wise max over processes (every process calls it at the same point)."""
        return self._global_max(values)


def global_max(accelerator, values: list[int]) -> list[int]:
    """Element-wise max of `values` over the processes of `accelerator`."""
    if accelerator.num_processes == 1:
        return list(values)
    local = torch.tensor([values], device=accelerator.device)
    return accelerator.gather(local).amax(0).tolist()


class UpdatePacker:
    """Packs the logprob passes of a trainer; keeps its one-time decisions (probe results) and log lines.

    `forward` objects (`PackedForward`) provide: `__call__(input_ids, position_ids, labels)
    -> RowOutput`, `key` (one per model), `module` (the causal LM), `attn_implementation`, `fp32`, `config` (the
    text config), `entropy` / `router_logits` (what TRL asked for) and `global_max(values)` (element-wise max over
    processes).
    """

    def __init__(self, max_packed_tokens: int | None = None, share_prefixes: bool = True):
        if max_packed_tokens is not None and max_packed_tokens < 1:
            raise ValueError(f"max_packed_tokens must be >= 1 or None, got {max_packed_tokens}")
        self.max_packed_tokens, self.share_prefixes = max_packed_tokens, share_prefixes
        self.probed: dict[int, bool] = {}
        self._said: set[str] = set()
        self.last_rows: list[list[int]] = []  # the latest plan (tests and benchmarks read it)

    def once(self, key: str, message: str, *args, level: int = logging.WARNING) -> None:
        if key not in self._said:
            self._said.add(key)
            logger.log(level, message, *args)

    def logps(self, forward, input_ids: torch.Tensor, attention_mask: torch.Tensor, logits_to_keep: int):
        """TRL's `(logps [B, C], entropies [B, C] | None, aux_loss | None)`, or None: use the padded forward."""
        if forward.attn_implementation not in PACKED_ATTENTION:
            self.once(f"attn:{forward.attn_implementation}", "pack_updates: attention %r has no exact packed path; "
                      "updates stay padded", forward.attn_implementation)
            return None
        if not self._verified(forward, input_ids, attention_mask):
            return None
        spans = real_spans(attention_mask)
        rows: list[list[Unit]] = []
        if spans is not None:
            starts, lengths = spans
            seqs = [input_ids[i, s : s + n] for i, (s, n) in enumerate(zip(starts, lengths, strict=True))]
            units, lcp = make_units(seqs, share=forward.tree and self.share_prefixes)
            if units:
                budget = self._budget(units, lengths)
                units = split_units(units, seqs, lcp, budget)
                rows = [[units[u] for u in r] for r in plan_rows([len(u) for u in units], budget)]
        holes, n_rows = forward.global_max([int(spans is None), len(rows)])
        if holes:  # every process falls back together: the padded forward makes other calls
            self.once("holes", "pack_updates: an attention_mask with holes (not one run of real tokens per row); "
                      "that batch stays padded")
            return None
        if n_rows == 0:  # no real token anywhere
            return None
        self.last_rows = [[m for u in r for m in u.members] for r in rows]
        self._describe(rows, lengths, input_ids.shape)
        prompt_width = input_ids.shape[1] - logits_to_keep
        built = [build_row(r, seqs, starts, prompt_width, logits_to_keep) for r in rows]
        built += [dummy_row(input_ids) for _ in range(n_rows - len(rows))]
        return self._run(forward, built, input_ids.shape[0], logits_to_keep)

    def _run(self, forward, rows: list[Row], batch_size: int, logits_to_keep: int):
        longest = max(row.input_ids.shape[1] for row in rows)
        release = rows[0].input_ids.device.type == "cpu" and longest * forward.config.hidden_size * 4 >= \
            RELEASE_MIN_BYTES
        with heap_released_in_backward(forward.module) if release else contextlib.nullcontext():
            outputs = [forward(row) for row in rows]
        logps = scatter(rows, [o.log_probs for o in outputs], batch_size, logits_to_keep)
        if release and logps.requires_grad:
            logps.register_hook(release_free_heap)  # runs when the backward reaches the rows
        entropies = None
        if forward.entropy:
            entropies = scatter(rows, [o.entropy for o in outputs], batch_size, logits_to_keep)
        aux = None
        if forward.router_logits:
            real = [(row, o) for row, o in zip(rows, outputs, strict=True) if row.real]
            aux = aux_loss([o.router_logits for _, o in real], [row.weight for row, _ in real], forward.config)
        return logps, entropies, aux

    def _budget(self, units: list[Unit], lengths: list[int]) -> int:
        """`max_packed_tokens`, or by default the largest unit (never more than the padded batch's tokens)."""
        longest = max(lengths)
        if self.max_packed_tokens is None:
            return max(len(u) for u in units)
        if longest > self.max_packed_tokens:
            self.once("oversized", "pack_updates: an episode of %d tokens exceeds max_packed_tokens=%d; each such "
                      "episode gets a row of its own", longest, self.max_packed_tokens)
        return self.max_packed_tokens

    def _describe(self, rows: list[list[Unit]], lengths: list[int], shape: torch.Size) -> None:
        packed = sum(len(u) for r in rows for u in r)
        self.once("first", "pack_updates: %d episodes (%d tokens, %d once shared prefixes are counted once) in %d "
                  "rows, instead of %d x %d = %d padded", len(lengths), sum(lengths), packed, len(rows), shape[0],
                  shape[1], shape[0] * shape[1], level=logging.INFO)

    def _verified(self, forward, input_ids: torch.Tensor, attention_mask: torch.Tensor) -> bool:
        if forward.key not in self.probed:
            window = getattr(forward.config, "sliding_window", None) or 0
            error = probe(forward, input_ids[attention_mask.bool()], max(PROBE_TOKENS, window + 8))
            ok = error <= PROBE_TOLERANCE[forward.fp32]
            self.probed[forward.key] = not forward.global_max([int(not ok)])[0]
            if not self.probed[forward.key]:
                self.once(f"probe:{forward.key}", "pack_updates: in a packed probe row an episode's logprobs moved "
                          "by %.2e against it alone (attention crossed documents?); this model's updates stay "
                          "padded", error)
        return self.probed[forward.key]


@torch.no_grad()
def probe(forward, tokens: torch.Tensor, n: int = PROBE_TOKENS) -> float:
    """Max |logprob difference| of episodes packed in one row vs each alone (0 if there are no tokens): a document
    and, after it, two episodes that share their first `n` tokens (a prefix tree where the model takes one). Runs
    four no-grad forwards of at most 4n tokens; every process runs it at the same call."""
    if tokens.numel() == 0:
        return 0.0
    n = max(2, min(n, tokens.numel() // 4)) if tokens.numel() >= 8 else 2
    tokens = tokens.repeat(-(-4 * n // tokens.numel()))[: 4 * n]
    shared, a, b, other = tokens.split(n)
    seqs = [other, torch.cat([shared, a]), torch.cat([shared, b])]
    units, _ = make_units(seqs, share=forward.tree)
    width = max(seq.shape[0] for seq in seqs)  # every token a "completion" column: scatter lays out each episode

    def logps(units_, seqs_):
        row = build_row(units_, seqs_, [0] * len(seqs_), 0, width)
        return scatter([row], [forward(row).log_probs], len(seqs_), width)

    packed = logps(units, seqs)
    alone = [logps(make_units([seq], False)[0], [seq])[0] for seq in seqs]
    return max((packed[i].float() - a.float()).abs().max().item() for i, a in enumerate(alone))
