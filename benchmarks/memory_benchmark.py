"""Memory and speed benchmark of one training step per (model preset, attention backend, sequence length).

Each point runs in a fresh subprocess (so peaks don't leak between points and an OOM kills only that point): build
the preset model from its config (random init, no hub), make ``[batch, length]`` random token ids, run forward +
backward with ``labels`` (``--lm-head chunked``: SinkMoe's loss in chunks; ``--lm-head fused``: TRL's chunked LM
head, as SFTTrainer and GRPOTrainer use), and report peak memory during the steps minus memory before them (CPU: RSS via VmHWM, the
memory the OS had to give; CUDA: ``torch.cuda.max_memory_allocated``, bf16, after a compiling warm-up step), the
median step time and tokens/s. OOM, timeouts and crashes are reported per point; the other points still run.
Outputs in ``--out``: ``memory_benchmark.{json,csv,md,png}``; ``--numerics`` adds ``bench_numerics.py``'s
bf16 error and rollout/training agreement tables.

``--mode grpo`` measures one real ``MultiTurnGRPOTrainer`` step instead (TRL's batch building, logprob passes, loss,
backward and optimizer step; the trainer's defaults, activation checkpointing included) on synthetic multi-turn
episodes: ``--episodes`` lists batches, each ``LENxN[+LENxN...]`` (a group of N episodes of LEN tokens per term:
a quarter prompt shared by the group, as GRPO's groups share their prompt, then sampled turns of 64 tokens between
observations of 192), handed to the trainer in place of its rollout. ``--packing padded documents packed`` runs each
with TRL's padded update, with packed rows of whole episodes (``share_prefixes`` off) and with the default packed
rows (a group's prompt computed once); ``step_s`` is the trainer's ``time/update_s`` (wall), ``cpu_s`` the step's CPU time (less
disturbed by other jobs on a shared machine), the peak covers the whole step.

    python benchmarks/memory_benchmark.py --backends eager sink_flex --lengths 1024 2048 4096 8192
    python benchmarks/memory_benchmark.py --device cuda --presets gpt-oss-20b-4l --backends eager flex_attention sink_flex
    python benchmarks/memory_benchmark.py --mode grpo --backends sink_flex --episodes 8192x2 1024x2+8192x2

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
PACKINGS = ("padded", "documents", "packed")
SAMPLED_TOKENS, OBSERVED_TOKENS = 64, 192  # turn structure of the synthetic GRPO episodes


@dataclasses.dataclass
class Point:
    preset: str
    backend: str
    length: int
    batch: int
    device: str = "cpu"
    checkpointing: bool = False  # activation checkpointing of the decoder layers
    experts: str | None = None  # experts implementation of MoE presets (None: transformers' choice)
    lm_head: str = "model"  # step: model (full logits) | chunked (SinkMoe's loss_chunk_size) | fused (TRL's head)
    status: str = "ok"  # ok | oom | timeout | unsupported: <why> | error: <message>
    peak_gb: float | None = None  # CPU: peak RSS during the step minus RSS before it; CUDA: max allocated minus before
    baseline_gb: float | None = None  # memory before the step (model, inputs, interpreter)
    step_s: float | None = None  # median of --steps steps (CUDA: after one untimed warm-up step that compiles)
    tokens_per_s: float | None = None
    load_avg: float | None = None  # 1-minute load average when the point finished: timings on a busy machine lie
    mode: str = "step"  # step: forward + backward with labels; grpo: one MultiTurnGRPOTrainer step
    episodes: str | None = None  # grpo: the batch, "LENxN[+LENxN...]" (one group of N episodes per term)
    packing: str | None = None  # grpo: padded (TRL's [B, T] update) | documents (no prefix sharing) | packed
    beta: float = 0.0  # grpo: KL coefficient (> 0 adds the reference model's logprob pass)
    tokens: int | None = None  # grpo: real tokens of the batch
    padded_tokens: int | None = None  # grpo: B x T of TRL's padded layout
    rows: int | None = None  # grpo, packed: rows of the policy pass
    cpu_s: float | None = None  # grpo: CPU seconds of the step incl. optimizer (all threads; less noisy than wall)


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
    if point.mode == "grpo":
        return run_grpo_point(point, seed, steps)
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
    head = {}
    if point.lm_head == "chunked":
        if not hasattr(model.config, "loss_chunk_size"):
            raise SystemExit(f"--lm-head chunked: {type(model).__name__} has no loss_chunk_size (SinkMoe has)")
        model.config.loss_chunk_size = 1024
    if point.lm_head == "fused":
        from trl.trainer import add_fused_lm_head

        from trainer import adapter

        add_fused_lm_head(model)
        adapter.fit_lm_head_tile(model, torch.device(point.device))  # the tiles the trainers use
        head = {"fused_lm_head": True}
    ids = torch.randint(0, model.config.vocab_size, (point.batch, point.length), device=point.device)

    def step():
        model(input_ids=ids, labels=ids, **head).loss.backward()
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


def parse_episodes(spec: str) -> list[tuple[int, int]]:
    """``"1024x2+8192x2"`` -> ``[(1024, 2), (8192, 2)]``: (tokens per episode, episodes in the group)."""
    try:
        groups = [tuple(int(v) for v in term.split("x")) for term in spec.split("+")]
    except ValueError:
        groups = []
    if not groups or any(len(g) != 2 or g[0] < 2 or g[1] < 2 for g in groups):
        raise SystemExit(f"error: --episodes {spec!r}: expected LENxN[+LENxN...] with LEN >= 2 and N >= 2")
    if len({n for _, n in groups}) != 1:
        raise SystemExit(f"error: --episodes {spec!r}: every group needs the same N (GRPO's num_generations)")
    return groups


def synthetic_episodes(groups: list[tuple[int, int]], vocab: int, seed: int) -> list:
    """Multi-turn episodes of exactly the given lengths: a quarter prompt (one per group), then sampled turns (loss
    tokens) between observations; rewards differ inside a group, so advantages are not zero."""
    import torch

    from trainer import Episode

    g = torch.Generator().manual_seed(seed)
    episodes = []
    for task, (length, n) in enumerate(groups):
        prompt = torch.randint(3, vocab, (max(1, length // 4),), generator=g).tolist()
        for j in range(n):
            e = Episode(row={"task_id": str(task)}, prompt_ids=list(prompt))
            turn = 0
            while (left := length - len(e)) > 0:
                size = min(left, OBSERVED_TOKENS if turn % 2 else SAMPLED_TOKENS)
                ids = torch.randint(3, vocab, (size,), generator=g).tolist()
                if turn % 2:
                    e.add_context(ids)
                else:
                    e.add_sampled(ids, None)
                turn += 1
            e.finish("complete", j / (n - 1))
            episodes.append(e)
    return episodes


class _NoEnv:
    """The env the trainer is built with; its rollouts are replaced by the synthetic episodes."""

    def reset(self, *, seed=None, options=None):
        return [{"role": "user", "content": "-"}], {}

    def step(self, action):
        return [], 0.0, True, False, {}


def run_grpo_point(point: Point, seed: int, steps: int) -> Point:
    """One MultiTurnGRPOTrainer step (after a warm-up step on CUDA) on synthetic episodes; peak memory of the step."""
    import atexit
    import shutil
    import tempfile

    import torch
    from datasets import Dataset
    from transformers import AutoModelForCausalLM, TrainerCallback

    import modeling_sinkmoe  # noqa: F401
    from modeling_sinkmoe.tiny import build_tokenizer
    from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

    groups = parse_episodes(point.episodes)
    tokenizer = build_tokenizer()
    episodes = synthetic_episodes(groups, len(tokenizer), seed)
    cuda, warmup = point.device == "cuda", int(point.device == "cuda")
    memory, tmp = _Memory(point.device), tempfile.mkdtemp(prefix="grpo-bench-")
    atexit.register(shutil.rmtree, tmp, True)  # the saved preset and the trainer's output (each point is a process)
    torch.manual_seed(seed)
    kwargs = {"experts_implementation": point.experts} if point.experts else {}
    dtype = torch.bfloat16 if cuda else torch.float32
    AutoModelForCausalLM.from_config(PRESETS[point.preset](), dtype=dtype, **kwargs).save_pretrained(f"{tmp}/model")
    model = AutoModelForCausalLM.from_pretrained(f"{tmp}/model", attn_implementation=point.backend, dtype=dtype,
                                                 **kwargs)  # from a path, so TRL can build the reference model
    args = MultiTurnGRPOConfig(
        output_dir=f"{tmp}/out", per_device_train_batch_size=len(episodes), num_generations=groups[0][1],
        max_steps=warmup + steps, max_new_tokens_per_turn=SAMPLED_TOKENS, max_episode_tokens=max(max(
            length for length, _ in groups) + 1, SAMPLED_TOKENS + 1), learning_rate=1e-6, beta=point.beta,
        activation_checkpointing=point.checkpointing, pack_updates=point.packing != "padded",
        share_prefixes=point.packing == "packed", use_cpu=not cuda,
        bf16=cuda, report_to=[], save_strategy="no", logging_steps=1, log_episodes_steps=0, disable_tqdm=True,
        seed=seed, shuffle_dataset=False,
    )
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=_NoEnv, processing_class=tokenizer,
                                   train_dataset=Dataset.from_dict({"task_id": [str(i) for i in range(len(groups))]}))
    trainer.rollout_worker.run = lambda rows: episodes
    measured = {}

    class Measure(TrainerCallback):
        def on_step_begin(self, args, state, control, **kw):
            if state.global_step == warmup:
                measured["baseline"] = memory.start()
            measured["cpu_start"] = time.process_time()

        def on_step_end(self, args, state, control, **kw):
            if state.global_step > warmup:
                measured.setdefault("cpu", []).append(time.process_time() - measured["cpu_start"])

    trainer.add_callback(Measure())
    trainer.train()
    update_s = [e["time/update_s"] for e in trainer.state.log_history if "time/update_s" in e][warmup:]
    packer = trainer.update_packer
    tokens, step_s = sum(len(e) for e in episodes), statistics.median(update_s)
    return dataclasses.replace(
        point,
        peak_gb=round(memory.peak(), 3), baseline_gb=round(measured["baseline"], 3),
        step_s=round(step_s, 3), tokens=tokens,
        padded_tokens=len(episodes) * (max(len(e.prompt_ids) for e in episodes) +
                                       max(len(e.completion_ids) for e in episodes)),
        rows=len(packer.last_rows) if packer is not None and packer.last_rows else None,
        tokens_per_s=round(tokens / step_s, 1),
        load_avg=round(os.getloadavg()[0], 2), cpu_s=round(statistics.median(measured["cpu"]), 3),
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
    """Length x backend peak memory, the shape of the paper's table, with sink_flex's saving against eager; GRPO
    points get their own tables (:func:`markdown_grpo`)."""
    grpo = [p for p in points if p.mode == "grpo"]
    points = [p for p in points if p.mode != "grpo"]
    return "\n\n".join(t for t in (markdown_steps(points), markdown_grpo(grpo)) if t)


def markdown_steps(points: list[Point]) -> str:
    backends = list(dict.fromkeys(p.backend for p in points))
    lines = []
    for key in dict.fromkeys((p.preset, p.device, p.checkpointing, p.experts, p.lm_head) for p in points):
        preset, device, checkpointing, experts, lm_head = key
        group = [p for p in points if (p.preset, p.device, p.checkpointing, p.experts, p.lm_head) == key]
        by = {(p.length * p.batch, p.backend): p for p in group}
        saving = "eager" in backends and "sink_flex" in backends
        setting = "".join([", activation checkpointing" if checkpointing else "",
                           f", experts {experts}" if experts else "",
                           {"fused": ", TRL's fused LM head", "chunked": ", loss in chunks"}.get(lm_head, "")])
        lines += [f"\n**{preset}** on {device}{setting}: peak memory GB / step s", ""]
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


def markdown_grpo(points: list[Point]) -> str:
    """Batch x (backend, padded / packed) peak memory and update time of one GRPO step, with packed / padded."""
    lines = []
    for preset, device, checkpointing, beta in dict.fromkeys((p.preset, p.device, p.checkpointing, p.beta)
                                                             for p in points):
        group = [p for p in points if (p.preset, p.device, p.checkpointing, p.beta) == (preset, device,
                                                                                          checkpointing, beta)]
        by = {(p.episodes, p.backend, p.packing): p for p in group}
        backends = list(dict.fromkeys(p.backend for p in group))
        packings = [k for k in PACKINGS if any(p.packing == k for p in group)]
        ratio = "padded" in packings and "packed" in packings
        lines += [f"\n**{preset}** on {device}, one MultiTurnGRPOTrainer step"
                  f"{', activation checkpointing' if checkpointing else ''}{f', beta {beta}' if beta else ''}: "
                  "peak memory GB / update s / CPU s of the step", ""]
        header = [f"{b} {k}" for b in backends for k in packings] + [f"{b} packed/padded" for b in backends if ratio]
        lines.append("| episodes | tokens (padded layout) | " + " | ".join(header) + " |")
        lines.append("|---" * (len(header) + 2) + "|")
        for episodes in dict.fromkeys(p.episodes for p in group):
            some = next(p for p in group if p.episodes == episodes)
            layout = f"{some.tokens} ({some.padded_tokens})" if some.tokens else "-"
            cells = [_cell(by.get((episodes, b, k))) for b in backends for k in packings]
            cells += [_ratio(by.get((episodes, b, "padded")), by.get((episodes, b, "packed")))
                      for b in backends if ratio]
            lines.append(f"| {episodes.replace('+', ' + ')} | {layout} | " + " | ".join(cells) + " |")
    return "\n".join(lines).strip()


def _ratio(padded: Point | None, packed: Point | None) -> str:
    if not (padded and packed and padded.status == packed.status == "ok" and padded.peak_gb and padded.step_s):
        return "-"
    cells = [packed.peak_gb / padded.peak_gb, packed.step_s / padded.step_s]
    if padded.cpu_s and packed.cpu_s:
        cells.append(packed.cpu_s / padded.cpu_s)
    return " / ".join(f"{c:.2f}" for c in cells)


def _cell(p: Point | None) -> str:
    if p is None:
        return "-"
    if p.status != "ok":
        return p.status.split(":")[0].upper()
    return f"{p.peak_gb:.2f} / {p.step_s:.1f}" + (f" / {p.cpu_s:.1f}" if p.cpu_s is not None else "")


def plot(points: list[Point], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for key in dict.fromkeys((p.preset, p.backend, p.checkpointing, p.mode, p.packing) for p in points):
        ok = sorted((p.tokens or p.length * p.batch, p.peak_gb) for p in points
                    if (p.preset, p.backend, p.checkpointing, p.mode, p.packing) == key and p.status == "ok")
        if ok:
            label = f"{key[0]} {key[1]}" + (" +ckpt" if key[2] else "")
            label += f" GRPO {key[4]}" if key[3] == "grpo" else ""
            ax.plot(*zip(*ok, strict=True), marker="o", label=label)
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
    if args.mode == "grpo":
        return plan_grpo(args)
    points = []
    for preset in args.presets:
        limit = PRESETS[preset]().max_position_embeddings
        if max(args.lengths) > limit:
            raise SystemExit(f"error: {preset} reaches {limit} positions; --lengths asks for {max(args.lengths)}")
        for backend in args.backends:
            for length in args.lengths:
                points.append(Point(preset, backend, length, args.batch, args.device, bool(args.gradient_checkpointing),
                                    args.experts, args.lm_head, status=unsupported(preset, backend) or "ok"))
    return points


def plan_grpo(args) -> list[Point]:
    """GRPO points: --episodes (default: an episode pair per --lengths value) x backends x --packing."""
    specs = args.episodes or [f"{n}x2" for n in args.lengths]
    unknown = [k for k in args.packing if k not in PACKINGS]
    if unknown:
        raise SystemExit(f"error: unknown --packing {unknown}; choose from {PACKINGS}")
    checkpointing = True if args.gradient_checkpointing is None else args.gradient_checkpointing
    points = []
    for preset in args.presets:
        limit = PRESETS[preset]().max_position_embeddings
        for spec in specs:
            groups = parse_episodes(spec)
            longest = max(n for n, _ in groups)
            if longest > limit:
                raise SystemExit(f"error: {preset} reaches {limit} positions; --episodes {spec} asks for more")
            for backend in args.backends:
                for packing in args.packing:
                    points.append(Point(preset, backend, longest, sum(k for _, k in groups),
                                        args.device, checkpointing, args.experts, mode="grpo", episodes=spec,
                                        packing=packing, beta=args.beta,
                                        status=unsupported(preset, backend) or "ok"))
    return points


def main(argv: list[str] | None = None) -> list[Point]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--presets", nargs="+", default=["gpt-oss-small"], help=f"any of {sorted(PRESETS)}")
    parser.add_argument("--backends", nargs="+", default=["sink_flex", "eager"], help=f"any of {BACKENDS}")
    parser.add_argument("--lengths", nargs="+", type=int, default=[1024, 2048, 4096])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    parser.add_argument("--experts", default=None,
                        help="experts implementation: eager, batched_mm, grouped_mm, grouped_mm_recompute")
    parser.add_argument("--lm-head", choices=["model", "chunked", "fused"], default="model",
                        help="step: the model's own labels loss on [tokens, vocab] logits; SinkMoe's loss in chunks of "
                        "1024 tokens (loss_chunk_size); or TRL's chunked fused head, which SFTTrainer and GRPOTrainer use")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=1, help="training steps per point; the median is reported")
    parser.add_argument("--gradient-checkpointing", action=argparse.BooleanOptionalAction, default=None,
                        help="checkpoint the decoder layers (default: off for --mode step, on for --mode grpo, the "
                        "trainer's default)")
    parser.add_argument("--mode", choices=["step", "grpo"], default="step",
                        help="step: forward + backward with labels; grpo: one MultiTurnGRPOTrainer step")
    parser.add_argument("--episodes", nargs="+", default=None,
                        help="grpo: batches LENxN[+LENxN...] (default: LENx2 for each --lengths value)")
    parser.add_argument("--packing", nargs="+", default=list(PACKINGS), help=f"grpo: any of {PACKINGS}")
    parser.add_argument("--beta", type=float, default=0.0, help="grpo: KL coefficient (> 0: reference model pass)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per point")
    parser.add_argument("--numerics", action="store_true", help="also run benchmarks/bench_numerics.py at --lengths")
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
