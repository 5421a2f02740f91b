"""Memory and speed benchmark of one training step per (model preset, attention backend, sequence length).

Each point runs in a fresh subprocess (so peaks don't leak between points and an OOM kills only that point): build
the preset model from its config (random init, no hub), make ``[batch, length]`` random token ids, run forward +
backward with ``labels``, and report peak memory during the steps minus memory before them (CPU: RSS via VmHWM, the
memory the OS had to give; CUDA: ``torch.cuda.max_memory_allocated``, bf16, after a compiling warm-up step), the
median step time and tokens/s. OOM, timeouts and crashes are reported per point; the other points still run.
Outputs in ``--out``: ``memory_benchmark.{json,csv,md,png}``; ``--numerics`` adds ``bench_numerics.py``'s
bf16 error and rollout/training agreement tables.

    python recipes/memory_benchmark.py --backends eager sink_flex --lengths 1024 2048 4096 8192
    python recipes/memory_benchmark.py --device cuda --presets gpt-oss-20b-4l --backends eager flex_attention sink_flex

Presets are config factories in ``PRESETS``; add one to benchmark another shape.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

# The fixed CPU shape of the sink_flex issue: 4 layers alternating sliding (window 128) / full, GQA 8/2, 4 experts.
SMALL = dict(vocab_size=2048, hidden_size=256, intermediate_size=256, num_hidden_layers=4, num_attention_heads=8,
             num_key_value_heads=2, head_dim=32, num_local_experts=4, num_experts_per_tok=2, sliding_window=128,
             layer_types=["sliding_attention", "full_attention"] * 2)


def gpt_oss_cpu():
    """transformers' gpt-oss at the SMALL shape: the "gpt-oss-small" preset."""
    from transformers import GptOssConfig

    return GptOssConfig(**SMALL)


def gpt_oss_20b_shaped():
    """gpt-oss-20b's attention and expert shapes (64 heads / 8 KV, head_dim 64, window 128, 32 experts top-4) with
    4 layers instead of 24, so one GPU fits long sequences: the per-layer attention cost is the real model's."""
    from transformers import GptOssConfig

    return GptOssConfig(
        vocab_size=201088,
        hidden_size=2880,
        intermediate_size=2880,
        num_hidden_layers=4,
        num_attention_heads=64,
        num_key_value_heads=8,
        head_dim=64,
        num_local_experts=32,
        num_experts_per_tok=4,
        sliding_window=128,
        layer_types=["sliding_attention", "full_attention"] * 2,
    )


def sinkmoe_small():
    """SinkMoe at the SMALL shape, with a 64-token always-visible prefix on its sliding layers."""
    from modeling_sinkmoe import SinkMoeConfig

    return SinkMoeConfig(**SMALL, visible_prefix_length=64, max_position_embeddings=131072)


def qwen3_small():
    """A dense Qwen3 with no sinks and full attention everywhere: what sink_flex does for models without sinks."""
    from transformers import Qwen3Config

    dense = {k: v for k, v in SMALL.items() if k not in ("num_local_experts", "num_experts_per_tok", "sliding_window",
                                                         "layer_types")}
    return Qwen3Config(**{**dense, "intermediate_size": 512}, max_position_embeddings=131072)


PRESETS = {
    "gpt-oss-small": gpt_oss_cpu,
    "gpt-oss-20b-4l": gpt_oss_20b_shaped,
    "sinkmoe-small": sinkmoe_small,
    "qwen3-small": qwen3_small,
}
BACKENDS = ("eager", "sdpa", "flex_attention", "sink_flex")


@dataclasses.dataclass
class Point:
    preset: str
    backend: str
    length: int
    batch: int
    device: str = "cpu"
    checkpointing: bool = False  # activation checkpointing of the decoder layers
    experts: str | None = None  # experts implementation of MoE presets (None: transformers' choice)
    status: str = "ok"  # ok | oom | timeout | unsupported: <why> | error: <message>
    peak_gb: float | None = None  # CPU: peak RSS during the step minus RSS before it; CUDA: max allocated minus before
    baseline_gb: float | None = None  # memory before the step (model, inputs, interpreter)
    step_s: float | None = None  # median of --steps steps (CUDA: after one untimed warm-up step that compiles)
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


class _Memory:
    """Peak memory of the next steps: RSS on CPU (what the OS must provide), allocator peak on CUDA."""

    def __init__(self, device: str):
        import torch

        self.cuda, self.torch = device == "cuda", torch

    def start(self) -> float:
        if self.cuda:
            self.torch.cuda.synchronize()
            self.torch.cuda.reset_peak_memory_stats()
            self.before = self.torch.cuda.memory_allocated() / 2**30
        else:
            self.before = _status_kb("VmRSS") / 2**20
            if not _reset_peak_rss():
                print("warning: cannot reset VmHWM; peak includes model construction", file=sys.stderr)
        return self.before

    def peak(self) -> float:
        if self.cuda:
            self.torch.cuda.synchronize()
            return self.torch.cuda.max_memory_allocated() / 2**30 - self.before
        return _status_kb("VmHWM") / 2**20 - self.before


def run_point(point: Point, seed: int, steps: int) -> Point:
    """One measurement, in this process (the worker side)."""
    import torch
    from transformers import AutoModelForCausalLM

    import modeling_sinkmoe  # noqa: F401  (registers sink_flex and sinkmoe)

    torch.manual_seed(seed)
    dtype = torch.bfloat16 if point.device == "cuda" else torch.float32
    kwargs = {"experts_implementation": point.experts} if point.experts else {}
    model = AutoModelForCausalLM.from_config(
        PRESETS[point.preset](), attn_implementation=point.backend, dtype=dtype, **kwargs
    ).to(point.device)
    model.train()
    if point.checkpointing:
        model.activation_checkpointing_enable()
    ids = torch.randint(0, model.config.vocab_size, (point.batch, point.length), device=point.device)

    def step():
        model(input_ids=ids, labels=ids).loss.backward()
        model.zero_grad(set_to_none=False)  # keep grad buffers: later steps allocate what the first one did

    if point.device == "cuda":
        step()  # compile and allocate once, untimed
    memory = _Memory(point.device)
    baseline = memory.start()
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        step()
        if point.device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    step_s = statistics.median(times)
    return dataclasses.replace(
        point,
        peak_gb=round(memory.peak(), 3),
        baseline_gb=round(baseline, 3),
        step_s=round(step_s, 3),
        tokens_per_s=round(point.batch * point.length / step_s, 1),
        load_avg=round(os.getloadavg()[0], 2),
    )


def spawn_point(point: Point, seed: int, steps: int, timeout: float) -> Point:
    """Run `point` in a fresh interpreter, so peaks don't leak between points and an OOM kills only that point."""
    cmd = [sys.executable, __file__, "--worker", json.dumps(dataclasses.asdict(point)), "--seed", str(seed),
           "--steps", str(steps)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
    except subprocess.TimeoutExpired:
        return dataclasses.replace(point, status="timeout")
    if proc.returncode in (-9, 137):  # SIGKILL, almost always the OOM killer
        return dataclasses.replace(point, status="oom")
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["?"])[-1]
        status = "oom" if "out of memory" in tail.lower() else f"error: {tail[:200]}"
        return dataclasses.replace(point, status=status)
    return Point(**json.loads(proc.stdout.strip().splitlines()[-1]))


def unsupported(preset: str, backend: str) -> str | None:
    """Why this model class refuses this backend (transformers would raise at load), or None."""
    from transformers import AutoModelForCausalLM

    import modeling_sinkmoe  # noqa: F401

    model_class = AutoModelForCausalLM._model_mapping[type(PRESETS[preset]())]
    flag = {"sdpa": "_supports_sdpa", "flex_attention": "_supports_flex_attn"}.get(backend)
    if flag and not getattr(model_class, flag, False):
        return f"unsupported: {model_class.__name__} does not support {backend}"
    return None


def markdown(points: list[Point]) -> str:
    """Length x backend peak memory, the shape of the paper's table, with sink_flex's saving against eager."""
    backends = list(dict.fromkeys(p.backend for p in points))
    lines = []
    for preset, device, checkpointing in dict.fromkeys((p.preset, p.device, p.checkpointing) for p in points):
        group = [p for p in points if (p.preset, p.device, p.checkpointing) == (preset, device, checkpointing)]
        by = {(p.length * p.batch, p.backend): p for p in group}
        saving = "eager" in backends and "sink_flex" in backends
        lines += [f"\n**{preset}** on {device}{', activation checkpointing' if checkpointing else ''}: "
                  "peak memory GB / step s", ""]
        lines.append("| tokens | " + " | ".join(backends) + (" | sink_flex saving vs eager |" if saving else " |"))
        lines.append("|---" * (len(backends) + 1 + saving) + "|")
        for tokens in sorted({t for t, _ in by}):
            cells = [_cell(by.get((tokens, b))) for b in backends]
            if saving:
                e, f = by.get((tokens, "eager")), by.get((tokens, "sink_flex"))
                ok = e and f and e.status == f.status == "ok" and e.peak_gb
                cells.append(f"{100 * (1 - f.peak_gb / e.peak_gb):.0f}%" if ok else "-")
            lines.append(f"| {tokens} | " + " | ".join(cells) + " |")
    return "\n".join(lines).strip()


def _cell(p: Point | None) -> str:
    if p is None:
        return "-"
    if p.status != "ok":
        return p.status.split(":")[0].upper()
    return f"{p.peak_gb:.2f} / {p.step_s:.1f}"


def plot(points: list[Point], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for key in dict.fromkeys((p.preset, p.backend, p.checkpointing) for p in points):
        ok = sorted((p.length * p.batch, p.peak_gb) for p in points
                    if (p.preset, p.backend, p.checkpointing) == key and p.status == "ok")
        if ok:
            ax.plot(*zip(*ok, strict=True), marker="o", label=f"{key[0]} {key[1]}" + (" +ckpt" if key[2] else ""))
    ax.set(xscale="log", yscale="log", xlabel="tokens per step", ylabel="peak memory (GB)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plan(args) -> list[Point]:
    """Every point to measure, checked before anything runs."""
    unknown = [p for p in args.presets if p not in PRESETS] + [b for b in args.backends if b not in BACKENDS]
    if unknown:
        raise SystemExit(f"error: unknown preset/backend {unknown}; presets: {sorted(PRESETS)}, backends: {BACKENDS}")
    if any(n < 1 for n in args.lengths) or args.batch < 1 or args.steps < 1:
        raise SystemExit("error: lengths, --batch and --steps must be >= 1")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise SystemExit("error: --device cuda but no CUDA GPU is visible")
    points = []
    for preset in args.presets:
        limit = PRESETS[preset]().max_position_embeddings
        if max(args.lengths) > limit:
            raise SystemExit(f"error: {preset} reaches {limit} positions; --lengths asks for {max(args.lengths)}")
        for backend in args.backends:
            for length in args.lengths:
                points.append(Point(preset, backend, length, args.batch, args.device, args.gradient_checkpointing,
                                    args.experts, status=unsupported(preset, backend) or "ok"))
    return points


def main(argv: list[str] | None = None) -> list[Point]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["gpt-oss-small"], help=f"any of {sorted(PRESETS)}")
    parser.add_argument("--backends", nargs="+", default=["sink_flex", "eager"], help=f"any of {BACKENDS}")
    parser.add_argument("--lengths", nargs="+", type=int, default=[1024, 2048, 4096])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--experts", default=None, help="experts implementation: eager, batched_mm, grouped_mm")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=1, help="training steps per point; the median is reported")
    parser.add_argument("--gradient-checkpointing", action="store_true", help="checkpoint the decoder layers")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per point")
    parser.add_argument("--numerics", action="store_true", help="also run recipes/bench_numerics.py at --lengths")
    parser.add_argument("--out", type=Path, default=Path("outputs/memory_benchmark"))
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)

    if args.worker:
        point = run_point(Point(**json.loads(args.worker)), args.seed, args.steps)
        print(json.dumps(dataclasses.asdict(point)))
        return [point]

    points = []
    for point in plan(args):
        if point.status == "ok":
            point = spawn_point(point, args.seed, args.steps, args.timeout)
        print(json.dumps(dataclasses.asdict(point)), flush=True)
        points.append(point)
    write_outputs(points, args.out)
    print(markdown(points))
    if args.numerics:
        from bench_numerics import main as numerics_main

        numerics_main(["--lengths", *map(str, args.lengths), "--device", args.device,
                       "--out", str(args.out / "numerics")])
    return points


def write_outputs(points: list[Point], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = [dataclasses.asdict(p) for p in points]
    (out / "memory_benchmark.json").write_text(json.dumps(rows, indent=2))
    with open(out / "memory_benchmark.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=[f.name for f in dataclasses.fields(Point)])
        writer.writeheader()
        writer.writerows(rows)
    (out / "memory_benchmark.md").write_text(markdown(points) + "\n")
    plot(points, out / "memory_benchmark.png")


if __name__ == "__main__":
    main()
