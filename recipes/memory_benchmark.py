"""Attention-memory benchmark: peak RSS and time of one training step per (backend, sequence length).

Each point runs in a fresh subprocess (so peaks don't leak between points and an OOM kills only that point):
build the preset model from its config (random init, no hub), make ``[batch, length]`` random token ids, record RSS,
reset the kernel's peak-RSS counter, run forward + backward with ``labels``, and report peak RSS minus the RSS before
the step, step time and tokens/s. Results go to ``<out>/memory_benchmark.{csv,json}`` and a markdown table on stdout.

    python recipes/memory_benchmark.py --backends sink_flex eager --lengths 1024 2048 4096

Extend by adding a preset to ``PRESETS`` (a config factory) or a column to ``Point``. CPU only for now: RSS is what
it measures (a CUDA variant would read ``torch.cuda.max_memory_allocated``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def gpt_oss_cpu():
    """The fixed CPU config of the sink_flex issue: 4 layers alternating sliding (window 128) / full, GQA 8/2."""
    from transformers import GptOssConfig

    return GptOssConfig(
        vocab_size=2048,
        hidden_size=256,
        intermediate_size=256,
        num_hidden_layers=4,
        num_attention_heads=8,
        num_key_value_heads=2,
        head_dim=32,
        num_local_experts=4,
        num_experts_per_tok=2,
        sliding_window=128,
        layer_types=["sliding_attention", "full_attention"] * 2,
    )


PRESETS = {"gpt_oss_cpu": gpt_oss_cpu}


@dataclasses.dataclass
class Point:
    preset: str
    backend: str
    length: int
    batch: int
    checkpointing: bool = False  # gradient checkpointing of the decoder layers
    status: str = "ok"  # ok | oom | timeout | error: <message>
    peak_gb: float | None = None  # peak RSS during the step minus RSS before it
    baseline_gb: float | None = None  # RSS before the step (model, inputs, interpreter)
    step_s: float | None = None  # fastest of --steps steps
    tokens_per_s: float | None = None
    load_avg: float | None = None  # 1-minute load average when the point finished: timings on a busy machine lie


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise KeyError(field)


def _reset_peak_rss() -> bool:
    """Resets VmHWM to the current RSS (Linux >= 4.0); False where that is not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def run_point(
    preset: str, backend: str, length: int, batch: int, seed: int, steps: int = 1, checkpointing: bool = False
) -> Point:
    """One measurement, in this process (the worker side)."""
    import torch
    from transformers import AutoModelForCausalLM

    import modeling_sinkmoe  # noqa: F401  (registers sink_flex)

    torch.manual_seed(seed)
    model = AutoModelForCausalLM.from_config(PRESETS[preset](), attn_implementation=backend, dtype=torch.float32)
    model.train()
    if checkpointing:
        model.gradient_checkpointing_enable()
    ids = torch.randint(0, model.config.vocab_size, (batch, length))
    baseline_kb = _status_kb("VmRSS")
    if not _reset_peak_rss():
        print("warning: cannot reset VmHWM; peak includes model construction", file=sys.stderr)
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        model(input_ids=ids, labels=ids).loss.backward()
        times.append(time.perf_counter() - start)
        model.zero_grad(set_to_none=False)  # keep grad buffers: later steps allocate what the first one did
    step_s = min(times)
    peak_kb = _status_kb("VmHWM")
    return Point(
        preset,
        backend,
        length,
        batch,
        checkpointing,
        peak_gb=round((peak_kb - baseline_kb) / 2**20, 3),
        baseline_gb=round(baseline_kb / 2**20, 3),
        step_s=round(step_s, 2),
        tokens_per_s=round(batch * length / step_s, 1),
        load_avg=round(os.getloadavg()[0], 2),
    )


def spawn_point(
    preset: str, backend: str, length: int, batch: int, seed: int, steps: int, checkpointing: bool, timeout: float
) -> Point:
    cmd = [sys.executable, __file__, "--worker", "--presets", preset, "--backends", backend]
    cmd += ["--lengths", str(length), "--batch", str(batch), "--seed", str(seed), "--steps", str(steps)]
    cmd += ["--gradient-checkpointing"] if checkpointing else []
    failed = dict(preset=preset, backend=backend, length=length, batch=batch, checkpointing=checkpointing)
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
    except subprocess.TimeoutExpired:
        return Point(**failed, status="timeout")
    if proc.returncode in (-9, 137):  # SIGKILL, almost always the OOM killer
        return Point(**failed, status="oom")
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        status = "oom" if "memory" in tail.lower() else f"error: {tail[:200]}"
        return Point(**failed, status=status)
    return Point(**json.loads(proc.stdout.strip().splitlines()[-1]))


def markdown(points: list[Point]) -> str:
    lines = [
        "| preset | backend | checkpointing | tokens | peak - before (GB) | step (s) | tokens/s | load avg | status |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for p in points:
        cells = [
            p.preset,
            p.backend,
            p.checkpointing,
            p.length * p.batch,
            p.peak_gb,
            p.step_s,
            p.tokens_per_s,
            p.load_avg,
            p.status,
        ]
        lines.append("| " + " | ".join("-" if c is None else str(c) for c in cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[Point]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["gpt_oss_cpu"], choices=sorted(PRESETS))
    parser.add_argument("--backends", nargs="+", default=["sink_flex", "eager"])
    parser.add_argument("--lengths", nargs="+", type=int, default=[1024, 2048, 4096])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=1, help="training steps per point; the fastest is reported")
    parser.add_argument("--gradient-checkpointing", action="store_true", help="checkpoint the decoder layers")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per point")
    parser.add_argument("--out", type=Path, default=Path("outputs/memory_benchmark"))
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        point = run_point(
            args.presets[0],
            args.backends[0],
            args.lengths[0],
            args.batch,
            args.seed,
            args.steps,
            args.gradient_checkpointing,
        )
        print(json.dumps(dataclasses.asdict(point)))
        return [point]

    points = []
    for preset in args.presets:
        for backend in args.backends:
            for length in args.lengths:
                point = spawn_point(
                    preset,
                    backend,
                    length,
                    args.batch,
                    args.seed,
                    args.steps,
                    args.gradient_checkpointing,
                    args.timeout,
                )
                print(json.dumps(dataclasses.asdict(point)), flush=True)
                points.append(point)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [dataclasses.asdict(p) for p in points]
    (args.out / "memory_benchmark.json").write_text(json.dumps(rows, indent=2))
    with open(args.out / "memory_benchmark.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else [f.name for f in dataclasses.fields(Point)])
        writer.writeheader()
        writer.writerows(rows)
    print(markdown(points))
    return points


if __name__ == "__main__":
    main()
