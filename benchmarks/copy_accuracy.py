"""Teacher-forced accuracy of policies on tau2's expert episodes: the agent's tokens, and the tool-call arguments that
the context already holds (what a policy must copy to call a tool right on a task it never saw).

    python benchmarks/copy_accuracy.py --models PATH [PATH ...] --split test            # tau2's 40 retail test tasks
    python benchmarks/copy_accuracy.py --models PATH --split synth-test --num_tasks 40  # customers never trained on

Sampled pass^1 on held-out tasks is 0 for every small policy here, so it cannot show how close a policy is. This
measures the step that fails first: each task's expert episode (`envs.OracleAgent` with the scripted user, recorded
through the rollout worker, as the SFT data is) is read once by each model, and at every agent token the model's
argmax is compared with the expert's token. A *copy value* is a string (or number) argument of an expert tool call
that appears verbatim earlier in the conversation (an email, a user or order id, an item id the tools returned); it is
copied when the argmax is right on every one of its tokens. Values that only the policy prompt and the tools'
schemas hold (a cancel reason's enum) and values nowhere in the context are counted apart. Writes
`copy_accuracy.json` to `--output_dir`. Not a test; greedy, no sampling, so two runs give the same numbers.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # the recipes' shared code
import recipe_utils as ru  # noqa: E402

TOOL_CALL = re.compile(r"<tool_call>(.*?)</tool_call>", re.DOTALL)


@dataclass
class CopyArguments:
    models: list[str] = field(default_factory=list, metadata={
        "help": "Checkpoints to read the episodes with (paths, or `smollm2`); they must share one tokenizer."})
    split: str = field(default="test", metadata={"help": "tau2 split, or synth-train / synth-test."})
    task_ids: list[str] | None = field(default=None, metadata={"help": "Tasks to read (default: the whole split)."})
    num_tasks: int | None = field(default=None, metadata={"help": "Only the first N tasks of the split."})
    task_seed: int = field(default=0, metadata={"help": "Seed of the synthesized splits."})
    attn_implementation: str = field(default="sink_flex", metadata={"help": "eager, sdpa, sink_flex, ..."})
    output_dir: str = field(default="outputs/copy-accuracy", metadata={"help": "Where copy_accuracy.json goes."})


@dataclass
class Span:
    """One argument value of an expert tool call: its tokens' positions in the episode, and where the context before
    its turn holds it."""

    name: str  # the argument's name (of the innermost dict holding it)
    value: str
    positions: list[int]
    source: str  # "conversation", "prompt" (the policy and tools' schemas only), "none" or "unlocated"


def agent_runs(mask: list[int]) -> list[tuple[int, int]]:
    """`(start, end)` of each maximal run of 1s in `mask`: one per agent turn."""
    runs, start = [], None
    for i, m in enumerate([*mask, 0]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            runs.append((start, i))
            start = None
    return runs


def _leaves(value, key: str = "") -> list[tuple[str, object]]:
    """`(argument name, value)` of every string or number inside `value`, in JSON order."""
    if isinstance(value, dict):
        return [leaf for k, v in value.items() for leaf in _leaves(v, k)]
    if isinstance(value, list):
        return [leaf for v in value for leaf in _leaves(v, key)]
    return [] if isinstance(value, bool) or value is None else [(key, value)]


def argument_spans(tokenizer, ids: list[int], mask: list[int], first_user: str) -> list[Span]:
    """Every argument value inside the `<tool_call>` JSON of an agent turn, located by its JSON text inside that
    call in the turn's decoded text; decoding prefix by prefix maps characters to tokens (exact for ASCII, which
    tau2's ids are). The conversation is the decoded text before the turn from the first user message on (user
    messages, tool results and the agent's earlier turns); before it come the policy prompt and the tools' schemas.
    An empty value, or one whose JSON text is not found as written (escaped characters), is kept with source
    "unlocated"."""
    spans, context = [], tokenizer.decode(ids)
    cut = context.find(first_user)
    if cut < 0:
        raise ValueError("the first user message is not in the rendered episode: the chat template rewrites it, so "
                         "the conversation cannot be told from the prompt")
    for start, end in agent_runs(mask):
        turn = ids[start:end]
        text = tokenizer.decode(turn)
        calls = list(TOOL_CALL.finditer(text))
        if not calls:  # a message to the user: nothing to locate, and no prefix to decode
            continue
        ends = [len(tokenizer.decode(turn[:i + 1])) for i in range(len(turn))]  # char end of each token
        before = tokenizer.decode(ids[:start])
        prompt, conversation = before[:cut], before[cut:]
        for call in calls:
            try:
                arguments = json.loads(call.group(1)).get("arguments", {})
            except (json.JSONDecodeError, AttributeError):
                continue
            cursor = call.start(1)
            for name, raw in _leaves(arguments):
                value, written = str(raw), json.dumps(raw)
                quoted = isinstance(raw, str)
                at = text.find(written, cursor, call.end(1)) if not quoted or written[1:-1] == value else -1
                if at < 0 or not value.strip():
                    spans.append(Span(name, value, [], "unlocated"))
                    continue
                at += quoted  # past the opening quote
                cursor = at + len(value)  # token i holds characters ends[i - 1] .. ends[i]
                positions = [start + i for i, e in enumerate(ends) if e > at and (i == 0 or ends[i - 1] < cursor)]
                source = "conversation" if value in conversation else "prompt" if value in prompt else "none"
                spans.append(Span(name, value, positions, source))
    return spans


def score(logits_argmax: list[int], ids: list[int], mask: list[int], spans: list[Span]) -> dict:
    """Counts for one episode (`copy_by_name`: copied and all copy values per argument name); `logits_argmax[p]` is
    the model's guess for token `p + 1`."""
    right = [logits_argmax[p - 1] == ids[p] for p in range(1, len(ids))]
    agent = [right[p - 1] for p in range(1, len(ids)) if mask[p]]
    out = {"agent_tokens": len(agent), "agent_right": sum(agent),
           "unlocated_values": sum(s.source == "unlocated" for s in spans)}
    for kind, source in (("copy", "conversation"), ("prompt", "prompt"), ("other", "none")):
        chosen = [s for s in spans if s.source == source]
        hits = [[right[p - 1] for p in s.positions] for s in chosen]
        out |= {f"{kind}_values": len(chosen), f"{kind}_values_right": sum(all(h) for h in hits),
                f"{kind}_tokens": sum(map(len, hits)), f"{kind}_tokens_right": sum(map(sum, hits))}
        if kind == "copy":
            by_name = out["copy_by_name"] = {}
            for span, h in zip(chosen, hits, strict=True):
                copied, seen = by_name.get(span.name, (0, 0))
                by_name[span.name] = [copied + all(h), seen + 1]
    return out


def record(args: CopyArguments, tokenizer, eos_ids: list[int]) -> list[dict]:
    """The expert's episode of every task: ids, agent mask and argument spans."""
    from functools import partial

    import gymnasium

    import envs
    from envs.catalog import row_task
    from trainer.expert import record_expert_episodes
    from trainer.rendering import ChatRenderer

    tasks = ru.task_set("retail", args.split, args.task_ids, args.num_tasks, args.task_seed)
    solved, unsolved = record_expert_episodes(
        partial(gymnasium.make, "SinkFlex/Tau2Retail-v0", user="scripted"), ChatRenderer(tokenizer, eos_ids),
        [dict(row) for row in tasks], lambda row: envs.OracleAgent(row_task("retail", row), "retail"))
    for e in unsolved:
        print(f"note: task {e.row['task_id']!r} left out: its expert episode ended {e.reason!r}")
    episodes = []
    for e in solved:
        mask = [0] * len(e.prompt_ids) + list(e.env_mask)
        first_user = next(m["content"] for m in e.messages if m["role"] == "user")
        try:
            spans = argument_spans(tokenizer, e.token_ids, mask, first_user)
        except ValueError as error:
            raise ru.RecipeError(f"task {e.row['task_id']!r}: {error}") from error
        episodes.append({"task_id": str(e.row["task_id"]), "ids": e.token_ids, "mask": mask, "spans": spans})
    return episodes


def read(model, episodes: list[dict]) -> dict:
    """Sum of `score` over the episodes for one model, one forward per episode."""
    import torch

    totals: dict = {}
    with torch.no_grad():
        for e in episodes:
            logits = model(input_ids=torch.tensor([e["ids"]]), logits_to_keep=0).logits[0]
            counts = score(logits.argmax(-1).tolist(), e["ids"], e["mask"], e["spans"])
            by_name = totals.setdefault("copy_by_name", {})
            for name, (copied, seen) in counts.pop("copy_by_name").items():
                old = by_name.get(name, (0, 0))
                by_name[name] = [old[0] + copied, old[1] + seen]
            for k, v in counts.items():
                totals[k] = totals.get(k, 0) + v
    return totals


def rates(t: dict) -> dict:
    def ratio(a, b):
        return round(t[a] / t[b], 4) if t[b] else None
    return {"agent_token_accuracy": ratio("agent_right", "agent_tokens"),
            "copy_token_accuracy": ratio("copy_tokens_right", "copy_tokens"),
            "copy_values_exact": ratio("copy_values_right", "copy_values"),
            "prompt_values_exact": ratio("prompt_values_right", "prompt_values"),
            "other_values_exact": ratio("other_values_right", "other_values")}


def main(argv: list[str] | None = None) -> list[dict]:
    from transformers import HfArgumentParser

    (args,) = HfArgumentParser(CopyArguments).parse_args_into_dataclasses(argv)
    if not args.models:
        raise ru.RecipeError("--models needs at least one checkpoint")
    tokenizer, eos_ids = ru.load_tokenizer(args.models[0])
    episodes = record(args, tokenizer, eos_ids)
    rows = []
    for path in args.models:
        start = time.perf_counter()
        model, other, _ = ru.load_model(path, ru.check_attn_implementation(args.attn_implementation))
        if other.get_vocab() != tokenizer.get_vocab():
            raise ru.RecipeError(f"{path!r} has another tokenizer than {args.models[0]!r}; read them apart")
        totals = read(model.eval(), episodes)
        rows.append({"model": ru.shown_path(path), **rates(totals), **totals,
                     "seconds": round(time.perf_counter() - start, 1)})
        r = rows[-1]
        names = ", ".join(f"{k} {a}/{n}" for k, (a, n) in sorted(r["copy_by_name"].items(), key=lambda x: -x[1][1]))
        print(f"{path}: agent tokens {r['agent_token_accuracy']}, copy values exact {r['copy_values_exact']} "
              f"({r['copy_values_right']} of {r['copy_values']}: {names}), other values exact "
              f"{r['other_values_exact']}")
    if not any(r["copy_values"] + r["prompt_values"] + r["other_values"] for r in rows):
        print("note: no tool-call argument was found: this checks `<tool_call>{json}</tool_call>` turns only")
    out = Path(args.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"split": None if args.task_ids else args.split, "task_ids": [e["task_id"] for e in episodes],
            "episodes": len(episodes), "tokens": sum(len(e["ids"]) for e in episodes)}
    ru.write_atomic(out / "copy_accuracy.json", json.dumps({**meta, "models": rows}, indent=2))
    return rows


if __name__ == "__main__":
    ru.run_main(main)
