"""One-shot GPU check of sink_flex (at most ~8 minutes): the ``cuda`` tests, then a CUDA peak-memory table.

    python tests/gpu_check.py                 # tests + table
    python tests/gpu_check.py --skip-tests    # table only

The table uses the fixed GptOss config of benchmarks/memory_benchmark.py (4 layers, sliding 128 / full, GQA 8/2) in
bf16, batch 1, one forward + backward with labels after one warm-up step (so compilation is not timed), and reports
``torch.cuda.max_memory_allocated`` during the step minus the memory allocated before it, the number of graphs the
compiled flex region holds in this process so far (``flex_cuda.compiled_graph_count``; lengths are dynamic, so it
should stay at 1-2 across all lengths) and how many flex calls ran uncompiled (the "without torch.compile" warning,
counted per call; must be 0, and sink_flex refuses such calls with ``FlexNotCompiledError``). Points that would start
after ``--budget`` seconds are skipped, an OOM is reported and the next point still runs. Paste the output in notes.
"""

from __future__ import annotations

import argparse
import gc
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(backend: str, length: int, dtype) -> dict:
    import warnings

    import torch
    import torch.nn.attention.flex_attention as torch_flex
    from transformers import AutoModelForCausalLM

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from memory_benchmark import gpt_oss_cpu  # the "gpt-oss-small" preset

    import modeling_sinkmoe  # noqa: F401
    from modeling_sinkmoe.sink_flex import flex_cuda

    torch.manual_seed(0)
    torch_flex._WARNINGS_SHOWN.discard("flex_attention_performance")  # count every uncompiled call, not the first
    caught = warnings.catch_warnings(record=True)
    seen = caught.__enter__()
    warnings.simplefilter("always")
    model = AutoModelForCausalLM.from_config(gpt_oss_cpu(), attn_implementation=backend, dtype=dtype).cuda().train()
    ids = torch.randint(0, model.config.vocab_size, (1, length), device="cuda")
    try:
        model(input_ids=ids, labels=ids).loss.backward()  # warm-up / compile
        model.zero_grad(set_to_none=True)
        torch.cuda.synchronize()
        before = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        model(input_ids=ids, labels=ids).loss.backward()
        torch.cuda.synchronize()
        step = time.perf_counter() - start
        peak = (torch.cuda.max_memory_allocated() - before) / 2**30
        return {"status": "ok", "peak_gb": round(peak, 3), "step_s": round(step, 3), "tok_s": round(length / step),
                "graphs": flex_cuda.compiled_graph_count(), "uncompiled": _uncompiled(seen)}
    except torch.OutOfMemoryError:
        return {"status": "oom", "graphs": flex_cuda.compiled_graph_count(), "uncompiled": _uncompiled(seen)}
    except flex_cuda.FlexNotCompiledError as exc:
        return {"status": f"refused: {str(exc)[:60]}", "uncompiled": _uncompiled(seen) + 1}
    finally:
        caught.__exit__(None, None, None)
        del model, ids
        gc.collect()
        torch.cuda.empty_cache()


def _uncompiled(records) -> int:
    return sum("flex_attention called without torch.compile" in str(w.message) for w in records)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--skip-tests", action="store_true")
    parser.add_argument("--budget", type=float, default=450.0, help="seconds after which no new point starts")
    parser.add_argument("--eager", nargs="+", type=int, default=[2048, 8192, 16384])
    parser.add_argument("--sink-flex", nargs="+", type=int, default=[2048, 8192, 16384, 65536, 131072])
    args = parser.parse_args()
    t0 = time.time()

    import torch

    if not torch.cuda.is_available():
        print("no CUDA GPU: nothing to check")
        return 1
    print(f"torch {torch.__version__}, {torch.cuda.get_device_name()}")
    rc = 0
    if not args.skip_tests:
        cmd = [sys.executable, "-m", "pytest", "-m", "cuda", "-q", "-rA", "tests/test_sink_flex_cuda.py"]
        rc = subprocess.call(cmd, cwd=ROOT, timeout=max(60.0, args.budget - 120))
        print(f"cuda tests: exit code {rc} after {time.time() - t0:.0f} s", flush=True)

    rows = []
    for backend, lengths in (("eager", args.eager), ("sink_flex", args.sink_flex)):
        for length in lengths:
            if time.time() - t0 > args.budget:
                rows.append((backend, length, {"status": "skipped (budget)"}))
                continue
            result = measure(backend, length, torch.bfloat16)
            rows.append((backend, length, result))
            print(backend, length, result, flush=True)
    print("\n| backend | tokens | peak - before (GiB) | step (s) | tokens/s | compiled flex graphs (process) "
          "| uncompiled flex calls | status |\n|---|---|---|---|---|---|---|---|")
    for backend, length, r in rows:
        cells = [backend, length, r.get("peak_gb", "-"), r.get("step_s", "-"), r.get("tok_s", "-"),
                 r.get("graphs", "-"), r.get("uncompiled", "-"), r["status"]]
        print("| " + " | ".join(str(c) for c in cells) + " |")
    print(f"\ntotal {time.time() - t0:.0f} s")
    return rc


if __name__ == "__main__":
    sys.exit(main())
