"""Attention-kernel speed: sink_flex with sinks, sink_flex without, and PyTorch's SDPA (no sinks), same shapes.

    python benchmarks/attention_speed.py --lengths 1024 2048 4096 8192 --heads 8 --kv-heads 2 --head-dim 32
    python benchmarks/attention_speed.py --decode --lengths 1024 8192 --heads 9 --kv-heads 3 --head-dim 64
    python benchmarks/attention_speed.py --decode --batch 16 --groups 2 --shared-mask --lengths 8192
    python benchmarks/attention_speed.py --decode --batch 8 --padded --shared-mask --lengths 1024 8192
    python benchmarks/attention_speed.py --tree --lengths 2048 8192
    python benchmarks/attention_speed.py --window 128 --lengths 2048 8192 --heads 8 --kv-heads 8 --head-dim 64

One forward + backward of the attention function alone (q/k/v require grad, the loss is sum(out^2)) per point, best
of `--repeats`, fp32; with `--decode`, one decode step instead (one query over the cached keys, no grad, the mean of
50 steps); with `--tree`, fwd+bwd of one packed GRPO row instead: two episodes of each length sharing their first
quarter, laid out as a prefix tree (the shared tokens once), with the kernel sink_flex picks (the CPU flash kernel
per tree part) and with the blockwise kernel forced; SDPA runs each episode alone. SDPA has no sink term, so its
time is the floor a sink kernel is measured against: the table's ratio is sink_flex-with-sinks time over SDPA time.
Decode also times transformers' `sdpa` attention function (its checks and output layout around the same kernel),
the attention function a model without sinks runs instead of sink_flex. With `--window W`, fwd+bwd of a sliding
layer instead: sink_flex (the flash kernel on band parts) against its blockwise kernel; SDPA has no sliding path
(a dense mask would be S x S), so its full causal time is printed beside them; `--tree --window W` is the packed
row of a sliding layer. Not a test: run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import time
from types import SimpleNamespace

import torch
import torch.nn.functional as F


def _time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def _inputs(length: int, heads: int, kv_heads: int, head_dim: int, seed: int):
    """q, k, v (one row of `length` tokens) and the sinks, all requiring grad."""
    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(1, h, length, head_dim, generator=g).requires_grad_() for h in (heads, kv_heads, kv_heads))
    return q, k, v, torch.randn(heads, generator=g).requires_grad_()


def _kernel_times(q, k, v, sinks, sdpa, repeats: int, mask=None, **attention_kwargs) -> dict:
    """fwd+bwd times of `sdpa` (the caller's SDPA baseline) and of sink_flex on `mask`: with and without sinks
    (kernel choice auto), and with sinks on the blockwise kernel."""
    from modeling_sinkmoe import sink_flex

    def ours(s_aux, kernel="auto"):
        layer = torch.nn.Module()
        layer.config = SimpleNamespace(sink_flex_kernel=kernel)  # the kernel choice a model's config can carry
        out, _ = sink_flex.sink_flex_attention_forward(layer, q, k, v, mask, s_aux=s_aux, **attention_kwargs)
        out.square().sum().backward()

    return {"sdpa": _time(sdpa, repeats), "sink_flex_no_sinks": _time(lambda: ours(None), repeats),
            "sink_flex_sinks": _time(lambda: ours(sinks), repeats),
            "blockwise_sinks": _time(lambda: ours(sinks, "blockwise"), repeats)}


def point(length: int, heads: int, kv_heads: int, head_dim: int, repeats: int, seed: int = 0) -> dict:
    from modeling_sinkmoe import sink_flex

    q, k, v, sinks = _inputs(length, heads, kv_heads, head_dim, seed)
    scale = head_dim**-0.5

    def ours(s_aux):
        # no mask: causal over the whole row, the mask a model builds for an unpadded batch
        out, _ = sink_flex.sink_flex_attention_forward(torch.nn.Module(), q, k, v, None, scaling=scale, s_aux=s_aux)
        out.square().sum().backward()

    def sdpa():
        F.scaled_dot_product_attention(q, k, v, is_causal=True, scale=scale, enable_gqa=heads != kv_heads).square().sum().backward()

    times = {"sdpa": _time(sdpa, repeats), "sink_flex_no_sinks": _time(lambda: ours(None), repeats),
             "sink_flex_sinks": _time(lambda: ours(sinks), repeats)}
    return _row(length, times)


def window_point(length: int, window: int, heads: int, kv_heads: int, head_dim: int, repeats: int,
                 seed: int = 0) -> dict:
    """fwd+bwd of a sliding layer's row (causal, `window` keys per query): sink_flex with and without sinks (kernel
    choice auto: the flash kernel on band parts), with sinks on the blockwise kernel, and SDPA's full causal
    attention without sinks (a window reads fewer keys, so SDPA here is an upper bound, not a floor)."""
    q, k, v, sinks = _inputs(length, heads, kv_heads, head_dim, seed)
    scale = head_dim**-0.5

    def sdpa():
        F.scaled_dot_product_attention(q, k, v, is_causal=True, scale=scale,
                                       enable_gqa=heads != kv_heads).square().sum().backward()

    times = _kernel_times(q, k, v, sinks, sdpa, repeats, scaling=scale, sliding_window=window)
    return _row(length, times, window=window)


def tree_point(length: int, heads: int, kv_heads: int, head_dim: int, repeats: int, seed: int = 0,
               window: int | None = None) -> dict:
    """fwd+bwd of a prefix-tree row (a quarter-length shared prompt, two 3/4-length branches): sink_flex with and
    without sinks (kernel choice auto), with sinks on the blockwise kernel, and SDPA over each episode alone (full
    causal: with a `window`, a sliding layer's tree, SDPA is an upper bound, not a floor)."""

    from modeling_sinkmoe import sink_flex

    shared, branch = length // 4, length - length // 4
    total = shared + 2 * branch
    reach = torch.tensor([total] * shared + [shared + branch] * branch + [total] * branch)
    position = torch.cat([torch.arange(shared), torch.arange(shared, length), torch.arange(shared, length)])
    mask = sink_flex.prefix_tree_block_mask(position, reach, window, 0)
    q, k, v, sinks = _inputs(total, heads, kv_heads, head_dim, seed)
    scale = head_dim**-0.5

    def sdpa():
        for rows in (torch.arange(length), torch.cat([torch.arange(shared), torch.arange(shared + branch, total)])):
            F.scaled_dot_product_attention(q[:, :, rows], k[:, :, rows], v[:, :, rows], is_causal=True, scale=scale,
                                           enable_gqa=heads != kv_heads).square().sum().backward()

    times = _kernel_times(q, k, v, sinks, sdpa, repeats, mask, scaling=scale)
    return _row(length, times, row_tokens=total, window=window)


def _row(length: int, times: dict[str, float], unit: float = 1.0, **extra) -> dict:
    """One table row: the times (in seconds times `unit`) and each sink_flex variant's ratio to SDPA (and to
    transformers' sdpa function, where it was timed)."""
    ratios = {"sinks_over_sdpa": round(times["sink_flex_sinks"] / times["sdpa"], 2),
              "no_sinks_over_sdpa": round(times["sink_flex_no_sinks"] / times["sdpa"], 2)}
    if "transformers_sdpa" in times:
        ratios["sinks_over_transformers_sdpa"] = round(times["sink_flex_sinks"] / times["transformers_sdpa"], 2)
    return {"length": length, **extra, **{k: round(t * unit, 4) for k, t in times.items()}, **ratios}


def _left_padding(batch: int, length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Row r's first r * length // (2 * batch) keys are padding: (the 2D attention mask transformers' mask function
    takes, the boolean [B, 1, 1, S] mask SDPA takes)."""
    keep = torch.ones(batch, length, dtype=torch.long)
    for r in range(batch):
        keep[r, : r * length // (2 * batch)] = 0
    return keep, keep.bool()[:, None, None, :]


def decode_point(length: int, heads: int, kv_heads: int, head_dim: int, repeats: int, batch: int, steps: int = 50,
                 seed: int = 0, shared_mask: bool = False, groups: int = 0, padded: bool = False) -> dict:
    """One decode step (one query over `length` cached keys, no grad), `steps` times per timing: sink_flex with and
    without sinks against SDPA without (a single query sees every key: `is_causal=False`). The mask is built on every
    call, as a model's first layer builds it; `shared_mask` builds it once, as the model's later layers share it.
    `groups`: the rows form that many groups whose first 3/4 of keys are copies of one row's (a batch of rollouts
    after a shared prompt), and sink_flex runs inside `sink_flex.shared_prefix` (SDPA reads every copy). `padded`: row
    r is left-padded by r * length // (2 * batch) keys (stacked caches of unequal prompts), given to sink_flex as
    transformers' mask function gives it and to SDPA as a boolean mask."""
    import contextlib

    from modeling_sinkmoe import sink_flex

    g = torch.Generator().manual_seed(seed)
    q = torch.randn(batch, heads, 1, head_dim, generator=g)
    k, v = (torch.randn(batch, kv_heads, length, head_dim, generator=g) for _ in range(2))
    sinks, scale, gqa = torch.randn(heads, generator=g), head_dim**-0.5, heads != kv_heads
    layout = contextlib.nullcontext()
    if groups:
        shared, spans = 3 * length // 4, []
        for first in range(groups):
            rows = torch.arange(first, batch, groups)
            k[rows, :, :shared], v[rows, :, :shared] = k[first, :, :shared], v[first, :, :shared]
            spans.append((rows, first, 0, shared))
        layout = sink_flex.shared_prefix(sink_flex.SharedPrefix(tuple(spans), torch.full((batch,), shared)))

    def repeat(fn):
        def run():
            with torch.no_grad():
                for _ in range(steps):
                    fn()
        return run

    module = torch.nn.Module()
    keep, sdpa_mask = _left_padding(batch, length) if padded else (None, None)

    def build_mask():
        if keep is None:
            return sink_flex.to_mask(None, module, q, k, None)
        return sink_flex.sink_flex_mask(batch, 1, length, q_offset=length - 1, attention_mask=keep)

    mask = build_mask() if shared_mask else None

    def ours(s_aux):
        with layout:
            sink_flex.sink_flex_attention_forward(module, q, k, v, mask if shared_mask else build_mask(),
                                                  scaling=scale, s_aux=s_aux)

    def sdpa():
        F.scaled_dot_product_attention(q, k, v, attn_mask=sdpa_mask, scale=scale, enable_gqa=gqa)

    from transformers.integrations.sdpa_attention import sdpa_attention_forward

    layer = SimpleNamespace(num_key_value_groups=heads // kv_heads, is_causal=True, training=False)

    def transformers_sdpa():  # the attention function attn_implementation="sdpa" runs, output layout included
        sdpa_attention_forward(layer, q, k, v, sdpa_mask, scaling=scale)

    times = {"sdpa": _time(repeat(sdpa), repeats) / steps,
             "transformers_sdpa": _time(repeat(transformers_sdpa), repeats) / steps,
             "sink_flex_no_sinks": _time(repeat(lambda: ours(None)), repeats) / steps,
             "sink_flex_sinks": _time(repeat(lambda: ours(sinks)), repeats) / steps}
    return _row(length, times, unit=1e3, batch=batch, shared_mask=shared_mask, groups=groups, padded=padded)


def _seconds(key: str):
    return lambda r: f"{r[key]:.3f}"


def _ratio(key: str):
    return lambda r: f"{r[key]:.2f}x"


def _blockwise_ratio(r: dict) -> str:
    return f"{r['blockwise_sinks'] / r['sink_flex_sinks']:.2f}x"


def _print_table(title: str, columns: list, rows: list[dict]) -> None:
    """The title line, a markdown table with a column per ``(header, cell of a row)``, then the rows as JSON."""
    print(title)
    print("| " + " | ".join(header for header, _ in columns) + " |")
    print("|---|" + "---:|" * (len(columns) - 1))
    for r in rows:
        print("| " + " | ".join(cell(r) for _, cell in columns) + " |")
    print(json.dumps(rows))


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", nargs="+", type=int, default=[1024, 2048, 4096])
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--kv-heads", type=int, default=2)
    parser.add_argument("--head-dim", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--decode", action="store_true", help="time decode steps (one query, no grad) instead")
    parser.add_argument("--batch", type=int, default=1, help="with --decode: sequences decoded together")
    parser.add_argument("--tree", action="store_true",
                        help="time a packed prefix-tree row of two episodes of each length (fwd+bwd) instead")
    parser.add_argument("--shared-mask", action="store_true",
                        help="with --decode: build the mask once, as a model's layers after the first share it")
    parser.add_argument("--groups", type=int, default=0,
                        help="with --decode: rows in this many groups sharing their first 3/4 of keys, decoded "
                             "inside sink_flex.shared_prefix (0: none)")
    parser.add_argument("--padded", action="store_true",
                        help="with --decode: rows left-padded by different amounts (0 to half the keys)")
    parser.add_argument("--window", type=int, default=None,
                        help="time a sliding layer with this window (fwd+bwd) instead, and its blockwise kernel")
    args = parser.parse_args(argv)
    if args.heads % args.kv_heads or min(args.lengths) < 1 or args.repeats < 1 or args.batch < 1:
        parser.error("heads must be a multiple of kv-heads; lengths, repeats and batch must be >= 1")
    if args.groups and (not args.decode or args.groups < 0 or args.batch % args.groups):
        parser.error("--groups needs --decode and must divide --batch")
    if args.padded and (not args.decode or args.groups):
        parser.error("--padded needs --decode and no --groups")
    if args.window is not None and (args.window < 1 or args.decode):
        parser.error("--window must be >= 1 and goes without --decode")
    shape = f"heads {args.heads} / kv {args.kv_heads}, head_dim {args.head_dim}"
    threads = torch.get_num_threads()
    ours = [("sink_flex, no sinks", _seconds("sink_flex_no_sinks")), ("sink_flex, sinks", _seconds("sink_flex_sinks"))]
    if args.decode:
        rows = [decode_point(n, args.heads, args.kv_heads, args.head_dim, args.repeats, args.batch,
                             shared_mask=args.shared_mask, groups=args.groups, padded=args.padded)
                for n in args.lengths]
        title = (f"{shape}, batch {args.batch}, fp32, {threads} threads; one decode step, ms (best of {args.repeats}; "
                 f"mask {'built once' if args.shared_mask else 'built every call'}"
                 f"{f'; {args.groups} groups sharing 3/4 of their keys' if args.groups else ''}"
                 f"{'; rows left-padded by 0 to 1/2 of the keys' if args.padded else ''})")
        # transformers' sdpa attention function beside the kernel: what a user switches from
        columns = [("cached tokens", lambda r: str(r["length"])), ("sdpa (no sinks)", _seconds("sdpa")),
                   ("transformers' sdpa function", _seconds("transformers_sdpa")), *ours,
                   ("sinks / sdpa", _ratio("sinks_over_sdpa")),
                   ("sinks / transformers' sdpa", _ratio("sinks_over_transformers_sdpa"))]
    elif args.tree:
        rows = [tree_point(n, args.heads, args.kv_heads, args.head_dim, args.repeats, window=args.window)
                for n in args.lengths]
        title = (f"{shape}, fp32, {threads} threads; fwd+bwd seconds (best of {args.repeats}); two episodes of each "
                 "length sharing a quarter: sink_flex on the packed prefix-tree row, SDPA per episode"
                 f"{f' (full causal; sink_flex with window {args.window})' if args.window else ''}")
        columns = [("episode tokens (row)", lambda r: f"{r['length']} ({r['row_tokens']})"),
                   ("sdpa per episode (no sinks)", _seconds("sdpa")), *ours,
                   ("blockwise, sinks", _seconds("blockwise_sinks")), ("sinks / sdpa", _ratio("sinks_over_sdpa")),
                   ("blockwise / sink_flex", _blockwise_ratio)]
    elif args.window is not None:
        rows = [window_point(n, args.window, args.heads, args.kv_heads, args.head_dim, args.repeats)
                for n in args.lengths]
        title = (f"{shape}, window {args.window}, fp32, {threads} threads; fwd+bwd seconds (best of {args.repeats}); "
                 "SDPA: full causal, no sinks")
        columns = [("tokens", lambda r: str(r["length"])), ("sdpa, full causal", _seconds("sdpa")), *ours,
                   ("blockwise, sinks", _seconds("blockwise_sinks")), ("blockwise / sink_flex", _blockwise_ratio)]
    else:
        rows = [point(n, args.heads, args.kv_heads, args.head_dim, args.repeats) for n in args.lengths]
        title = f"{shape}, fp32, {threads} threads; fwd+bwd seconds (best of {args.repeats})"
        columns = [("tokens", lambda r: str(r["length"])), ("sdpa (no sinks)", _seconds("sdpa")), *ours,
                   ("sinks / sdpa", _ratio("sinks_over_sdpa"))]
    _print_table(title, columns, rows)
    return rows


if __name__ == "__main__":
    main()
