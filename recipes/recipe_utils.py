"""What the recipes share: resolving the model (the tiny default included), checks that fail before any training
starts with one clear line, atomic file writes, complete-checkpoint bookkeeping, the learning-curve plot.

It holds no training logic; that is `trainer/`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import tempfile
import types
import typing
from pathlib import Path

import convert_smollm2
from recipe_base import COMPLETE_MARKER, RecipeError, cache_dir, run_main, write_folder_atomic  # noqa: F401  (re-exported)

BUILT_IN_ATTENTION = ("eager", "sdpa", "flex_attention", "flash_attention_2", "flash_attention_3", "sink_flex")


def default_tiny_checkpoint(size: str = "tiny") -> Path:
    """A random-init SinkMoe checkpoint of `size` in the cache folder, built offline the first time (seconds)."""
    from modeling_sinkmoe.tiny import build_tiny_checkpoint

    path = cache_dir() / ("tiny-sinkmoe" if size == "tiny" else f"{size}-sinkmoe")
    if not (path / COMPLETE_MARKER).exists():
        write_folder_atomic(path, lambda folder: build_tiny_checkpoint(folder, size=size))
    return path


SMOLLM2 = "smollm2"  # what --model_name_or_path (and the hf user's "model") may say for the converted SmolLM2
TINY = "tiny"  # what --model_name_or_path may say for the random-init tiny SinkMoe in the cache folder


def resolve_model_path(name_or_path: str | None) -> str | None:
    """`smollm2` / `tiny` (unless a folder of that name exists) mean the converted SmolLM2 / the random-init tiny
    SinkMoe; anything else is kept."""
    if name_or_path in (SMOLLM2, TINY) and not Path(name_or_path).exists():
        return str(convert_smollm2.default_checkpoint() if name_or_path == SMOLLM2 else default_tiny_checkpoint())
    return name_or_path


def env_id_for(domain: str, env_id: str) -> str:
    """`env_id`, unless it is one of ours registered for another tau2 domain: then the id of `domain`'s env, so that
    `--domain telecom` alone switches from a retail config's `SinkFlex/Tau2Retail-v0` to `SinkFlex/Tau2Telecom-v0`."""
    from envs import ENV_IDS

    registered = ENV_IDS.get(env_id, (None, {}))[1].get("domain")
    if registered in (None, domain):
        return env_id
    for other, (_, kwargs) in ENV_IDS.items():
        if kwargs.get("domain") == domain:
            return other
    raise RecipeError(f"env_id {env_id!r} is for tau2 domain {registered!r}, and no SinkFlex env id serves {domain!r}; "
                      f"pass --env_id")


def resolve_env_kwargs(env_kwargs: dict | None) -> dict:
    """The env kwargs with an `hf` user's `model: smollm2` resolved to the converted checkpoint."""
    kwargs = dict(env_kwargs or {})
    if kwargs.get("user") == "hf" and isinstance(kwargs.get("model"), str):
        kwargs["model"] = resolve_model_path(kwargs["model"])
    return kwargs


def check_attn_implementation(name: str | None) -> str:
    from transformers import AttentionInterface

    name = name or "sink_flex"
    known = set(BUILT_IN_ATTENTION) | set(AttentionInterface._global_mapping)
    if name not in known:
        raise RecipeError(f"unknown attn_implementation {name!r}; choose one of {', '.join(sorted(known))}")
    return name


DTYPES = ("auto", "float32", "bfloat16", "float16")


def check_dtype(dtype: str | None) -> str:
    if dtype not in (None, *DTYPES):
        raise RecipeError(f"unknown dtype {dtype!r}; choose one of {', '.join(DTYPES)}")
    return dtype or "auto"


def check_action_format(name_or_path: str, action_format: str) -> None:
    """With tool actions, the checkpoint's chat template must carry tool calls (read from its tokenizer alone)."""
    from trainer.rendering import ToolFormatError, check_tool_template

    if action_format == "text":
        return
    try:
        check_tool_template(load_tokenizer(name_or_path)[0])
    except ToolFormatError as e:
        raise RecipeError(str(e)) from e


def load_model(name_or_path: str | None, attn_implementation: str, dtype: str | None = None,
               action_format: str = "tools"):
    """(model, tokenizer, resolved path); any loading failure becomes a RecipeError naming the checkpoint. The chat
    template is checked for `action_format` before the weights load (a 20B load should not end on its tokenizer)."""
    import modeling_sinkmoe  # noqa: F401  (registers sinkmoe and sink_flex)
    from modeling_sinkmoe.loading import load_model_and_tokenizer

    path = str(resolve_model_path(name_or_path) or default_tiny_checkpoint())
    check_action_format(path, action_format)
    kwargs = {"dtype": dtype} if dtype not in (None, "auto") else {}
    try:
        model, tokenizer = load_model_and_tokenizer(path, attn_implementation=attn_implementation, **kwargs)
    except (OSError, ValueError, KeyError) as e:
        first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RecipeError(f"cannot load model {path!r}: {first_line}") from e
    return model, tokenizer, path


def parse_recipe_args(dataclasses_: tuple, default_config: Path, argv: list[str] | None) -> tuple:
    """TrlParser over `dataclasses_` with `--config default_config` unless one is given; bad values -> RecipeError."""
    from trl import TrlParser

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--config" not in argv:
        argv = ["--config", str(default_config), *argv]
    try:
        parsed = TrlParser(dataclasses_).parse_args_and_config(argv)
    except (ValueError, TypeError, FileNotFoundError) as e:  # argparse's own errors already exit with a message
        raise RecipeError(str(e).strip().splitlines()[0]) from e
    check_field_types(parsed[0], parsed[-1])
    return parsed


def resolve_task_ids(domain: str, split: str, task_ids: list[str] | None) -> list[str]:
    """`task_ids` checked against the domain (tau2 ids or synthesized ones; unknown ones listed), or the whole tau2
    split."""
    return [row["task_id"] for row in task_set(domain, split, task_ids)]


def task_set(domain: str, split: str, task_ids: list[str] | None = None, n: int | None = None, seed: int = 0):
    """The named tasks (tau2 ids of `domain` or synthesized ids), else `split` (a synthesized split: its first `n`
    verified tasks under `seed`), cut to the first `n`: a `datasets.Dataset` of `env.reset` options."""
    from datasets import Dataset

    from envs.catalog import load_tasks, task_rows

    try:
        if task_ids:
            rows = Dataset.from_list(task_rows(domain, [str(t) for t in task_ids]))
        else:
            rows = load_tasks(domain, split, n=n, seed=seed)
    except (ValueError, KeyError) as e:
        raise RecipeError(f"cannot load tasks: {e}") from e
    return rows if n is None else rows.select(range(min(n, len(rows))))


def task_dataset(domain: str, task_ids: list[str]):
    """Rows like `envs.load_tasks` gives, for the named tasks."""
    return task_set(domain, "named", task_ids)


def cuda_in_use(args) -> bool:
    import torch

    return torch.cuda.is_available() and not getattr(args, "use_cpu", False)


def cpu_threads_field():
    """The recipes' `cpu_threads` field (one help text for all of them)."""
    return dataclasses.field(default=None, metadata={
        "help": "torch threads of each process when it runs on CPU. Default: OMP_NUM_THREADS when you set it, else "
                "the cores this process may use, shared among the machine's local processes. Under `accelerate "
                "launch` OMP_NUM_THREADS is accelerate's (without `--cpu` it sets 1, its num_cpu_threads_per_process "
                "default, which would leave all but one core idle), so there only this field sets fewer."})


def use_cpu_threads(threads: int | None, args) -> int | None:
    """Set torch's thread count for a CPU run (see `cpu_threads_field`); a GPU run is left alone. Returns the count
    set, or None where torch keeps its own."""
    import torch

    if cuda_in_use(args):
        return None
    launched_by_accelerate = "ACCELERATE_DYNAMO_BACKEND" in os.environ  # set by every `accelerate launch`
    if threads is None and "OMP_NUM_THREADS" in os.environ and not launched_by_accelerate:
        return None  # the user's own setting, which torch already follows
    if threads is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
        threads = max(1, cores // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1"))))
    if threads < 1:
        raise RecipeError(f"cpu_threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    return threads


def load_tokenizer(name_or_path: str):
    """`(tokenizer, end-of-turn ids)` without the weights; the ids are TRL's `eos_token_ids` for this checkpoint."""
    from transformers import AutoTokenizer, GenerationConfig

    from modeling_sinkmoe.loading import TOKENIZER_FILES

    name_or_path = resolve_model_path(name_or_path)
    path = Path(name_or_path)
    if path.is_dir() and not any((path / f).exists() for f in TOKENIZER_FILES):
        raise RecipeError(f"cannot load model {name_or_path!r}: it holds no tokenizer")
    try:
        tokenizer = AutoTokenizer.from_pretrained(name_or_path)
    except (OSError, ValueError, KeyError) as e:
        first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise RecipeError(f"cannot load model {name_or_path!r}: {first_line}") from e
    try:
        eos = GenerationConfig.from_pretrained(name_or_path).eos_token_id
    except OSError:  # no generation_config.json: the tokenizer's eos alone, as TRL would use
        eos = None
    eos = [] if eos is None else [eos] if isinstance(eos, int) else list(eos)
    return tokenizer, eos if tokenizer.eos_token_id in eos else [tokenizer.eos_token_id, *eos]


def check_output_dir(output_dir: str, resume: str | bool | None, overwrite: bool) -> None:
    """Refuse to mix two runs in one folder: a non-empty output_dir needs --resume_from_checkpoint or --overwrite."""
    path = Path(output_dir)
    if not path.exists() or not any(path.iterdir()):
        return
    if overwrite:
        shutil.rmtree(path)
    elif not resume:
        raise RecipeError(
            f"output_dir {output_dir!r} already holds a run; pass --resume_from_checkpoint true to continue it, "
            "--overwrite_output_dir true to replace it, or another --output_dir"
        )


def check_field_types(*configs) -> None:
    """YAML values bypass argparse's conversion: catch a str/list/dict where the dataclass expects another type."""
    for config in configs:
        hints = typing.get_type_hints(type(config))
        for f in dataclasses.fields(config):
            value, expected = getattr(config, f.name), hints.get(f.name)
            allowed = _plain_types(expected)
            if value is None or allowed is None or isinstance(value, allowed):
                continue
            if float in allowed and isinstance(value, int) and not isinstance(value, bool):
                continue
            raise RecipeError(
                f"{type(config).__name__}.{f.name} must be {' or '.join(t.__name__ for t in allowed)}, "
                f"got {type(value).__name__} {value!r}"
            )


def _plain_types(hint) -> tuple[type, ...] | None:
    """The builtin types a hint admits, or None when it's anything fancier (enums, literals, unions of classes)."""
    plain = (bool, int, float, str, list, dict)
    args = typing.get_args(hint) if typing.get_origin(hint) in (typing.Union, types.UnionType) else (hint,)
    out = []
    for a in args:
        a = typing.get_origin(a) or a
        if a is type(None):
            continue
        if a not in plain:
            return None
        out.append(a)
    return tuple(out) or None


def probe_environment(env_factory, row: dict) -> None:
    """Reset one env on the first task: an unreachable user-simulator endpoint fails here, not mid-training."""
    try:
        env = env_factory()
        env.reset(options=row)
        env.close()
    except Exception as e:  # any failure here is a setup problem the user must fix
        raise RecipeError(f"environment failed to start: {type(e).__name__}: {e}") from e


def shown_path(path: str) -> str:
    """A path as written into a result file: the home folder as `~`, so the file can be shared as it is."""
    home = str(Path.home())
    return "~" + path[len(home):] if path.startswith(home + os.sep) else path


def write_atomic(path: Path, text: str) -> None:
    """Write to a temporary file beside `path`, then rename: readers never see half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def write_report(output_dir: str | Path, name: str, result: dict, markdown: str) -> None:
    """A benchmark's `name.json` (its result) and `name.md` (its table) in `output_dir`; the table is printed too."""
    out = Path(output_dir)
    write_atomic(out / f"{name}.json", json.dumps(result, indent=2))
    write_atomic(out / f"{name}.md", markdown)
    print(markdown)


def write_jsonl_atomic(path: Path, rows: list[dict]) -> None:
    write_atomic(path, "".join(json.dumps(r, default=str) + "\n" for r in rows))


def complete_checkpoints(output_dir: str) -> list[Path]:
    """`checkpoint-N` folders whose save finished (marked by the recipe's callback), oldest first."""
    found = [p for p in Path(output_dir).glob("checkpoint-*") if (p / COMPLETE_MARKER).exists()]
    return sorted(found, key=lambda p: int(p.name.split("-")[-1]))


def remove_incomplete_checkpoints(output_dir: str) -> list[Path]:
    """A save interrupted by Ctrl-C or a kill leaves a folder without the marker: it must never be resumed from."""
    broken = [p for p in Path(output_dir).glob("checkpoint-*") if not (p / COMPLETE_MARKER).exists()]
    for p in broken:
        shutil.rmtree(p)
    return broken


def plot_learning_curve(log_history: list[dict], path: Path) -> None:
    """Validation reward mean@1 and the two training proxies against step, as in the paper's figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = {
        "validation reward mean@1": "eval_traces/val_reward_mean@1",
        "training score proxy": "traces/train_score_proxy",
        "trajectory reward proxy": "traces/trajectory_reward_proxy",
    }
    fig, ax = plt.subplots(figsize=(6, 3.6), dpi=100)
    for label, key in series.items():
        points = [(row["step"], row[key]) for row in log_history if key in row]
        if points:
            ax.plot(*zip(*points, strict=True), marker="o", ms=3, label=label)
    ax.set_xlabel("step")
    ax.set_ylabel("reward")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
