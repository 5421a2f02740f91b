"""How fast episodes run against an LLM user behind a real server: the env pool's parallel calls against one at a time.

    python benchmarks/user_server_benchmark.py                          # transformers serve + SmolLM2, 8 episodes
    python benchmarks/user_server_benchmark.py --api_base http://127.0.0.1:8000/v1 --model NAME   # a running server

It starts `transformers serve` with the checkpoint (default: SmolLM2-135M-Instruct converted by
`convert_smollm2.py`) on a free port, `--continuous-batching` unless told otherwise, and runs the same retail
episodes twice through the rollout worker: every episode's env in its own thread (`env_workers` = episodes: their
user calls reach the server together) and one env at a time (`env_workers=1`: sequential calls). The agent is tau2's
expert (`envs.OracleAgent`), so both runs make the same number of user calls whatever the user says, and tau2's
grader scores them. Reports wall time, user calls, the server's prompt and completion tokens, and rewards; writes
`user_server_benchmark.json` to `--output_dir`. Not a test: run it alone on the machine whose numbers you report.
"""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # the recipes' shared code
import convert_smollm2  # noqa: E402
import recipe_utils as ru  # noqa: E402


@dataclass
class UserServerArguments:
    model: str | None = field(default=None, metadata={
        "help": "Checkpoint to serve (default: the converted SmolLM2), or with --api_base the served model's name."})
    api_base: str | None = field(default=None, metadata={"help": "A running server's /v1 URL; default: start one."})
    continuous_batching: bool = field(default=True, metadata={"help": "transformers serve --continuous-batching."})
    task_ids: list[str] = field(default_factory=lambda: ["113", "76", "81", "88"], metadata={
        "help": "Retail tasks, cycled to fill the episodes (default: the default job's, 4-6 agent turns)."})
    episodes: int = field(default=8, metadata={"help": "Episodes per run."})
    max_tokens: int = field(default=32, metadata={"help": "Tokens the user may write per reply."})
    timeout_s: float = field(default=300.0, metadata={"help": "The user's per-call timeout."})
    runs: list[str] = field(default_factory=lambda: ["parallel", "sequential"], metadata={
        "help": "parallel (one thread per episode) and/or sequential (one env at a time)."})
    ceiling: bool = field(default=True, metadata={
        "help": "Also time the served checkpoint's own batched generate in this process, batch 1 against batch "
        "`episodes` on a user-sized prompt: the most any server batching can gain on this machine."})
    output_dir: str = field(default="outputs/user-server-benchmark", metadata={"help": "Where the JSON goes."})


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(checkpoint: str, continuous_batching: bool, timeout_s: float = 300) -> tuple[subprocess.Popen, str]:
    """`transformers serve` on a free port, once `/v1/models` lists the checkpoint."""
    port = free_port()
    flags = ["--continuous-batching"] if continuous_batching else []
    proc = subprocess.Popen(["transformers", "serve", checkpoint, "--port", str(port), "--host", "127.0.0.1",
                             "--device", "cpu", "--log-level", "warning", *flags],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ru.RecipeError(f"transformers serve exited with status {proc.returncode} at start")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/v1/models", timeout=2) as r:
                if json.load(r)["data"]:
                    return proc, f"http://127.0.0.1:{port}/v1"
        except OSError:
            time.sleep(0.5)
    proc.kill()
    raise ru.RecipeError(f"transformers serve did not answer within {timeout_s:.0f} s")


def warm_up(api_base: str, model: str) -> None:
    """Import litellm and load the retail domain once, so that neither timed run pays for it (no call is made)."""
    import gymnasium

    import envs  # noqa: F401  (registers the ids)

    gymnasium.make("SinkFlex/Tau2Retail-v0", user="openai", model=model, api_base=api_base).close()


def run_episodes(a: UserServerArguments, api_base: str, model: str, workers: int) -> dict:
    import gymnasium
    from transformers import AutoTokenizer

    import envs
    from envs.tasks import get_task
    from trainer.budget import EXPERT_BUDGET
    from trainer.expert import record_expert_episodes
    from trainer.metrics import user_usage
    from trainer.rendering import ChatRenderer

    tokenizer = AutoTokenizer.from_pretrained(ru.default_tiny_checkpoint())  # renders the expert's turns only
    user = {"user": "openai", "model": model, "api_base": api_base, "timeout_s": a.timeout_s, "max_tokens": a.max_tokens}
    rows = [{"task_id": a.task_ids[i % len(a.task_ids)]} for i in range(a.episodes)]
    start = time.perf_counter()
    solved, unsolved = record_expert_episodes(
        partial(gymnasium.make, "SinkFlex/Tau2Retail-v0", **user), ChatRenderer(tokenizer, [tokenizer.eos_token_id]),
        rows, lambda row: envs.OracleAgent(get_task("retail", row["task_id"])),
        replace(EXPERT_BUDGET, max_turns=20, env_timeout_s=60, env_workers=workers))
    seconds = time.perf_counter() - start
    episodes = solved + unsolved
    usage = [user_usage(e) for e in episodes]
    return {"workers": workers, "seconds": round(seconds, 1), "episodes": len(episodes),
            "rewards": [e.reward for e in episodes], "reasons": sorted({e.reason for e in episodes}),
            "errors": [e.error for e in episodes if e.error],
            **{k: sum(u[k] for u in usage) for k in ("calls", "prompt_tokens", "completion_tokens")}}


def batching_ceiling(checkpoint: str, batch: int, new_tokens: int, prompt_tokens: int = 600) -> dict:
    """Seconds of `generate` (greedy, exactly `new_tokens`) at batch 1 and at `batch`, no server: `batch * t1 / tb` is
    how much faster `batch` concurrent calls can be than sequential ones, here, at best."""
    import torch
    from transformers import AutoModelForCausalLM

    model = AutoModelForCausalLM.from_pretrained(checkpoint).eval()
    ids = torch.randint(100, model.config.vocab_size - 100, (1, prompt_tokens), generator=torch.Generator().manual_seed(0))
    seconds = {}
    for b in (1, batch):
        start = time.perf_counter()
        with torch.no_grad():
            model.generate(ids.repeat(b, 1), attention_mask=torch.ones(b, prompt_tokens, dtype=torch.long),
                           max_new_tokens=new_tokens, min_new_tokens=new_tokens, do_sample=False)
        seconds[b] = time.perf_counter() - start
    return {"prompt_tokens": prompt_tokens, "new_tokens": new_tokens, "batch": batch,
            "seconds_batch_1": round(seconds[1], 2), f"seconds_batch_{batch}": round(seconds[batch], 2),
            "max_speedup": round(batch * seconds[1] / seconds[batch], 2)}


def main(argv: list[str] | None = None) -> dict:
    from transformers import HfArgumentParser

    (a,) = HfArgumentParser(UserServerArguments).parse_args_into_dataclasses(argv)
    proc, api_base, model = None, a.api_base, a.model
    if api_base is None:
        model = str(ru.resolve_model_path(a.model) if a.model else convert_smollm2.default_checkpoint())
        proc, api_base = start_server(model, a.continuous_batching)
    if model is None:
        raise ru.RecipeError("--api_base needs --model, the name the server serves")
    try:
        warm_up(api_base, model)
        runs = {}
        for name in a.runs:
            runs[name] = run_episodes(a, api_base, model, a.episodes if name == "parallel" else 1)
            print(f"{name}: {runs[name]['seconds']} s for {a.episodes} episodes, {runs[name]['calls']} user calls, "
                  f"rewards {runs[name]['rewards']}", flush=True)
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
    result = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}", "model": model,
              "server": "given" if a.api_base else "transformers serve" + " --continuous-batching" * a.continuous_batching,
              "max_tokens": a.max_tokens, "task_ids": a.task_ids, "runs": runs}
    if {"parallel", "sequential"} <= set(runs):
        result["speedup"] = round(runs["sequential"]["seconds"] / runs["parallel"]["seconds"], 2)
        print(f"parallel calls are {result['speedup']}x faster than sequential ones")
    if a.ceiling and a.api_base is None:
        result["ceiling"] = batching_ceiling(model, a.episodes, a.max_tokens)
        print(f"in-process generate, no server: batch {a.episodes} is {result['ceiling']['max_speedup']}x faster "
              f"than {a.episodes} calls at batch 1 ({result['ceiling']})")
    out = Path(a.output_dir)
    ru.write_atomic(out / "user_server_benchmark.json", json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    ru.run_main(main)
