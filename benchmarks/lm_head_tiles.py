"""Peak memory and time of TRL's fused LM head (log-probs and entropy, forward + backward) by token tile size, on CPU.

    python benchmarks/lm_head_tiles.py --vocab 49152 --hidden 576 --tokens 8192 --tile_tokens 4096 1024 256 64
    python benchmarks/lm_head_tiles.py --vocab 2048 --hidden 256 --tokens 14336 --tile_tokens 4096 2048 1024

The trainers set the tile with `trainer.adapter.fit_lm_head_tile`; its row is marked. Without Triton, TRL's torch
fallback holds several fp32 copies of a [tile tokens, min(vocab, 32768)] tile in backward, so the tile bounds the
head's memory. Each point runs in a fresh process: peak RSS above the RSS before the call, one call, fp32. Not a test:
run it on an otherwise idle machine.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

from memory_benchmark import _Memory


def point(vocab: int, hidden: int, tokens: int, tile_tokens: int) -> dict:
    import torch
    import trl.trainer.utils  # the head's backward imports it: loaded before measuring
    from trl.kernels import chunked_logprob

    chunked_logprob.TOKEN_CHUNK_SIZE = tile_tokens
    g = torch.Generator().manual_seed(0)
    h = torch.randn(tokens, hidden, generator=g).requires_grad_()
    w = (torch.randn(vocab, hidden, generator=g) * 0.02).requires_grad_()
    targets = torch.randint(0, vocab, (tokens,), generator=g)
    width = trl.trainer.utils._CHUNKED_LOGPROB_CHUNK_SIZE  # the vocabulary chunk TRL's fused head passes
    memory = _Memory("cpu")
    memory.start()
    start = time.perf_counter()
    logps, entropy, *_ = chunked_logprob.ChunkedLogProbFunction.apply(h, w, None, targets, 1.0, width, None, 1.0,
                                                                      ("log_probs", "entropy"))
    (logps.sum() + entropy.sum()).backward()
    return {"vocab": vocab, "hidden": hidden, "tokens": tokens, "tile_tokens": tile_tokens,
            "peak_gb": round(memory.peak(), 3), "s": round(time.perf_counter() - start, 2)}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--vocab", type=int, default=49152)
    parser.add_argument("--hidden", type=int, default=576)
    parser.add_argument("--tokens", type=int, default=8192)
    parser.add_argument("--tile_tokens", type=int, nargs="+", default=[4096, 1024, 256, 64])
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if min(args.vocab, args.hidden, args.tokens, *args.tile_tokens) < 1:
        raise SystemExit("error: --vocab, --hidden, --tokens and --tile_tokens must be >= 1")
    if args.worker:
        print(json.dumps(point(args.vocab, args.hidden, args.tokens, args.tile_tokens[0])))
        return []
    from trainer.adapter import lm_head_tile_tokens

    fitted, rows = lm_head_tile_tokens(args.vocab), []
    print(f"vocab {args.vocab}, hidden {args.hidden}, {args.tokens} tokens\n")
    print("| tile tokens | peak GB | s |\n|---|---|---|")
    for tile in args.tile_tokens:
        cmd = [sys.executable, __file__, "--worker", "--vocab", str(args.vocab), "--hidden", str(args.hidden),
               "--tokens", str(args.tokens), "--tile_tokens", str(tile)]
        row = json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.splitlines()[-1])
        rows.append(row)
        mark = " (the trainers' tile)" if tile == fitted else ""
        print(f"| {tile}{mark} | {row['peak_gb']:.2f} | {row['s']:.1f} |", flush=True)
    return rows


if __name__ == "__main__":
    main()
