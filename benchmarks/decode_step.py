"""One batched decode step of a rollout round, replayed alone: what it costs per row and what is fixed, and what
`torch.compile` makes of it.

    python benchmarks/decode_step.py                        # tiny SinkMoe, the default job's round: 2 tasks x 8 rows
    python benchmarks/decode_step.py --rows 16 --compile true

It runs the rollout benchmark's round once (`rollout_benchmark.py --modes on`: `CachedGenerate` over tau2 expert
observations, `reply_tokens` tokens a turn), keeps the inputs, the cache and the shared-prefix layout of its
`capture_step`-th decode step (by default one of the fifth turn, ~8.2K cached keys), then times that step alone: the
cache cropped back to its length before every call, on the first N rows of the batch for each N of `--rows` (the
shared-prefix groups cut to those rows). A least-squares line through the timings splits a step into a fixed part
and a part per row. `--compile true` also times the whole batch under `torch.compile(dynamic=True)`, with its
compile time and its largest logit difference to eager. Writes `decode_step.{json,md}` to `--output_dir`. Not a
test: run it alone on the machine whose numbers you report.
"""

from __future__ import annotations

import copy
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import rollout_benchmark as rb  # this folder is on sys.path when a benchmark runs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # the recipes' shared code
import recipe_utils as ru  # noqa: E402


@dataclass
class DecodeStepArguments:
    model_name_or_path: str | None = field(default=None, metadata={"help": "Checkpoint; default the tiny SinkMoe."})
    attn_implementation: str = field(default="sink_flex", metadata={"help": "eager, sdpa, sink_flex, ..."})
    task_ids: list[str] = field(default_factory=lambda: ["113", "76"], metadata={
        "help": "Retail tasks whose expert episodes give the observations (default: the default job's two)."})
    group_size: int = field(default=8, metadata={"help": "Episodes per task; they share the reset prompt."})
    reply_tokens: int = field(default=64, metadata={"help": "Tokens the model generates each turn."})
    capture_step: int = field(default=4 * 64 + 30, metadata={
        "help": "Which decode forward of the round to replay, counted from 1 (default: one of the fifth turn)."})
    rows: list[int] = field(default_factory=list, metadata={
        "help": "Replay the step on the batch's first N rows, for each N (default: all, 3/4, 1/2 and 1/4 of them)."})
    repeats: int = field(default=5, metadata={"help": "Timings per point; the best is reported."})
    steps: int = field(default=50, metadata={"help": "Replayed steps per timing."})
    compile: bool = field(default=False, metadata={"help": "Also time the whole batch under torch.compile."})
    output_dir: str = field(default="outputs/decode-step", metadata={"help": "Where the JSON and markdown go."})


def capture(model, generate, scripts, group_size: int, step: int) -> dict:
    """The keyword arguments of the round's `step`-th decode forward (its cache copied) and the layout it ran in."""
    from modeling_sinkmoe.sink_flex.shared import current_shared_prefix

    forward, seen, captured = model.forward, [0], {}

    def recording(*args, **kwargs):
        ids = kwargs.get("input_ids")
        if ids is not None and ids.shape[1] == 1:
            seen[0] += 1
            if seen[0] == step:
                captured.update(kwargs, cache=copy.deepcopy(kwargs["cache"]), layout=current_shared_prefix())
        return forward(*args, **kwargs)

    model.forward = recording
    try:
        rb.run_episodes(generate, scripts, group_size)
    finally:
        model.forward = forward
    if not captured:
        raise ru.RecipeError(f"the round has {seen[0]} decode steps, fewer than capture_step={step}")
    return captured


def first_rows(captured: dict, n: int) -> dict:
    """The captured step on the batch's first `n` rows: inputs and cache rows sliced, groups cut to those rows (a
    group left with one row is no group: that row reads its own copy)."""
    import torch

    from modeling_sinkmoe.sink_flex import SharedPrefix

    kwargs = {k: v[:n] if k in ("input_ids", "attention_mask", "position_ids") else v for k, v in captured.items()}
    cache = kwargs["cache"] = copy.deepcopy(captured["cache"])
    cache.batch_select_indices(torch.arange(n))
    layout = captured["layout"]
    if layout is not None:
        own_start, groups = layout.own_start[:n].clone(), []
        for members, source, k0, k1 in layout.groups:
            kept = members[members < n]
            if kept.numel() >= 2:
                if source >= n:  # the span is read from a kept member's own copy instead
                    span, source = k1 - k0, int(kept[0])
                    k1 = int(own_start[source])
                    k0 = k1 - span
                groups.append((kept, source, k0, k1))
            else:
                own_start[kept] -= k1 - k0
        layout = SharedPrefix(tuple(groups), own_start) if groups else None
    kwargs["layout"] = layout
    return kwargs


def replayer(model, kwargs: dict):
    """A zero-argument call of one step; each call first crops the cache back to its captured length."""
    import torch

    from modeling_sinkmoe.sink_flex import shared_prefix

    layout, cache = kwargs.pop("layout"), kwargs["cache"]
    length = cache.get_seq_length()

    def step():
        cache.crop(length - cache.get_seq_length())
        with torch.no_grad(), shared_prefix(layout):
            return model(**kwargs)

    return step


def best_ms(step, repeats: int, steps: int) -> float:
    step()  # the first call after a batch select allocates the cache's room to grow into
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            step()
        best = min(best, (time.perf_counter() - start) / steps)
    return best * 1e3


def main(argv: list[str] | None = None) -> dict:
    import numpy as np
    from transformers import HfArgumentParser

    (args,) = HfArgumentParser(DecodeStepArguments).parse_args_into_dataclasses(argv)
    batch = len(args.task_ids) * args.group_size
    args.rows = args.rows or sorted({max(batch * q // 4, 1) for q in (4, 3, 2, 1)}, reverse=True)
    if args.capture_step < 1 or args.repeats < 1 or args.steps < 1 or not all(0 < n <= batch for n in args.rows):
        raise ru.RecipeError(f"bad arguments: capture_step, repeats and steps must be >= 1 and rows in 1..{batch} "
                             f"(the batch is {len(args.task_ids)} tasks x {args.group_size})")
    attn = ru.check_attn_implementation(args.attn_implementation)
    task_ids = ru.resolve_task_ids("retail", "train", args.task_ids)
    model_path = str(ru.resolve_model_path(args.model_name_or_path) or ru.default_tiny_checkpoint())
    tokenizer, eos_ids = ru.load_tokenizer(model_path)
    scripts = rb.record_scripts(task_ids, tokenizer, eos_ids, None)
    model, tokenizer, _ = ru.load_model(model_path, attn)
    model.eval()
    with tempfile.TemporaryDirectory() as tmp:
        generates, _ = rb.build_trainer(model, tokenizer, task_ids, args.reply_tokens, args.group_size, tmp)
        captured = capture(model, generates["on"], scripts, args.group_size, args.capture_step)
    result = {"model": Path(model_path).name if args.model_name_or_path else "tiny SinkMoe (random init)",
              "attn_implementation": attn, "machine": rb.machine(), "capture_step": args.capture_step,
              "cached_keys": captured["cache"].get_seq_length(), "batch": batch, "points": {}}
    for n in args.rows:
        result["points"][n] = best_ms(replayer(model, first_rows(captured, n)), args.repeats, args.steps)
        print(f"{n} rows: {result['points'][n]:.2f} ms a step", flush=True)
    if len(set(args.rows)) >= 2:
        per_row, fixed = np.polyfit(list(result["points"]), list(result["points"].values()), 1)
        result["fixed_ms"], result["per_row_ms"] = float(fixed), float(per_row)
    if args.compile:
        result["compiled"] = compiled(model, captured, batch, args)
    ru.write_report(args.output_dir, "decode_step", result, markdown(result))
    return result


def compiled(model, captured: dict, batch: int, args: DecodeStepArguments) -> dict:
    """The whole batch's step under `torch.compile(dynamic=True)`: compile seconds, step ms, logits vs eager."""
    import torch

    eager = replayer(model, first_rows(captured, batch))
    reference = eager().logits
    forward = model.forward
    model.forward = torch.compile(forward, dynamic=True)
    try:
        step = replayer(model, first_rows(captured, batch))
        start = time.perf_counter()
        logits = step().logits
        seconds = time.perf_counter() - start
        ms = best_ms(step, args.repeats, args.steps)
    finally:
        model.forward = forward
    breaks = torch._dynamo.utils.counters["graph_break"]  # reason -> count, over this process's compiles
    return {"first_call_s": seconds, "step_ms": ms, "max_logit_diff": float((logits - reference).abs().max()),
            "same_argmax": bool((logits.argmax(-1) == reference.argmax(-1)).all()),
            "graph_breaks": sum(breaks.values()), "graph_break_reasons": len(breaks)}


def markdown(result: dict) -> str:
    lines = [f"One decode step of a rollout round, replayed: {result['model']}, {result['attn_implementation']}, "
             f"{result['cached_keys']} cached keys, {result['machine']}.", "",
             "| rows | step ms (best) |", "|---:|---:|"]
    lines += [f"| {n} | {ms:.2f} |" for n, ms in result["points"].items()]
    if "fixed_ms" in result:
        lines += ["", f"Fitted: {result['fixed_ms']:.2f} ms a step fixed + {result['per_row_ms']:.3f} ms a row."]
    if (c := result.get("compiled")) is not None:
        lines += ["", f"torch.compile(dynamic=True), {result['batch']} rows: first call {c['first_call_s']:.1f} s, "
                      f"then {c['step_ms']:.2f} ms a step; logits within {c['max_logit_diff']:.2e} of eager, "
                      f"argmax {'the same' if c['same_argmax'] else 'DIFFERENT'}; {c['graph_breaks']} graph breaks "
                      f"({c['graph_break_reasons']} reasons)."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    ru.run_main(main)
