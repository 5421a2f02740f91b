"""Attention-kernel speed: sink_flex with sinks, sink_flex without, and PyTorch's SDPA (no sinks), same shapes.

    python benchmarks/attention_speed.py --lengths 1024 2048 4096 8192 --heads 8 --kv-heads 2 --head-dim 32

One forward + backward of the attention function alone (q/k/v require grad, the loss is sum(out^2)) per point, best
of `--repeats`, fp32. SDPA has no sink term, so its time is the floor a sink kernel is measured against: the table's
ratio is sink_flex-with-sinks time over SDPA time. Sliding layers (`--window`) have no fused SDPA path (a dense mask
would be S x S), so only full causal attention is timed here. Not a test: run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.nn.functional as F


def _time(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def point(length: int, heads: int, kv_heads: int, head_dim: int, repeats: int, seed: int = 0) -> dict:
    from modeling_sinkmoe import sink_flex

    g = torch.Generator().manual_seed(seed)
    q, k, v = (torch.randn(1, h, length, head_dim, generator=g).requires_grad_() for h in (heads, kv_heads, kv_heads))
    sinks = torch.randn(heads, generator=g).requires_grad_()
    scale = head_dim**-0.5

    def ours(s_aux):
        # no mask: causal over the whole row, the mask a model builds for an unpadded batch
        out, _ = sink_flex.sink_flex_attention_forward(torch.nn.Module(), q, k, v, None, scaling=scale, s_aux=s_aux)
        out.square().sum().backward()

    def sdpa():
        F.scaled_dot_product_attention(q, k, v, is_causal=True, scale=scale, enable_gqa=heads != kv_heads).square().sum().backward()

    times = {"sdpa": _time(sdpa, repeats), "sink_flex_no_sinks": _time(lambda: ours(None), repeats),
             "sink_flex_sinks": _time(lambda: ours(sinks), repeats)}
    return {"length": length, **{k: round(t, 4) for k, t in times.items()},
            "sinks_over_sdpa": round(times["sink_flex_sinks"] / times["sdpa"], 2),
            "no_sinks_over_sdpa": round(times["sink_flex_no_sinks"] / times["sdpa"], 2)}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", nargs="+", type=int, default=[1024, 2048, 4096])
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--kv-heads", type=int, default=2)
    parser.add_argument("--head-dim", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    if args.heads % args.kv_heads or min(args.lengths) < 1 or args.repeats < 1:
        parser.error("heads must be a multiple of kv-heads; lengths and repeats must be >= 1")
    rows = [point(n, args.heads, args.kv_heads, args.head_dim, args.repeats) for n in args.lengths]
    print(f"heads {args.heads} / kv {args.kv_heads}, head_dim {args.head_dim}, fp32, {torch.get_num_threads()} threads;"
          f" fwd+bwd seconds (best of {args.repeats})")
    print("| tokens | sdpa (no sinks) | sink_flex, no sinks | sink_flex, sinks | sinks / sdpa |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['length']} | {r['sdpa']:.3f} | {r['sink_flex_no_sinks']:.3f} | {r['sink_flex_sinks']:.3f} | "
              f"{r['sinks_over_sdpa']:.2f}x |")
    print(json.dumps(rows))
    return rows


if __name__ == "__main__":
    main()
