"""Two CPU processes (gloo) under `accelerate launch`.

Fast: DDP where one rank's episodes last 1 turn and the other's 4: both ranks make the same number of (KV-cached)
generate calls with the same batch size, and training finishes (no hang).

Slow (`-m slow`): the same steps under 1 process (batch 2B) and under 2 processes (batch B each), DDP and FSDP2, on
the same scripted episodes: the same episodes at the same global batch positions; the loss of step 1, and of step 2
(where beta=0.1 adds a non-zero KL to the reference model), within 1e-5; the gradients of the first optimizer step
and the parameters after steps 1 and 2 within 1e-5 (fp32). Then real sampling on the toy env under DDP and FSDP2:
the reward rises.

The tests launch this file as the training script; a timeout turns a hang into a failure. `accelerate launch --cpu`
starts one process and leaves more to MPI, so the launch goes through `--multi_gpu` (torchrun) with every GPU hidden:
accelerate then runs MULTI_CPU over gloo, which the script checks. `--config_file recipes/accelerate/fsdp2.yaml` with
every GPU hidden is NOT FSDP in accelerate 1.16: it drops the FSDP plugin under MULTI_CPU and runs DDP
(`enable_fsdp_on_cpu` below keeps it, for the FSDP2 tests).

The exactness check uses plain SGD: Adam's first step is lr * g / (|g| + eps), which turns float-noise differences
of near-zero gradients into parameter differences of order lr (measured with AdamW at lr 1e-3: an expert weight whose
gradient is -3.4e-9 in one run and -3.1e-9 in the other moves 1.7e-5 apart; every other parameter within 1e-8).
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

STEPS, G = 2, 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_with_uneven_episodes(tiny_checkpoint, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    command = [sys.executable, "-m", "accelerate.commands.launch", "--multi_gpu", "--num_processes", "2",
               "--num_machines", "1", "--mixed_precision", "no", "--dynamo_backend", "no",
               "--main_process_port", str(_free_port()), __file__, str(tiny_checkpoint()), str(tmp_path)]
    try:
        out = subprocess.run(command, env=env, capture_output=True, text=True, timeout=420)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"2-process training did not finish in {exc.timeout} s (hang?)\n{exc.stderr}")
    assert out.returncode == 0, out.stderr[-4000:]
    results = [json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1)]
    turns = [set(r["turns"]) for r in results]
    assert turns == [{1}, {4}]  # rank 0 finishes after 1 turn, rank 1 after 4
    assert results[0]["generate_calls"] == results[1]["generate_calls"] == STEPS * 4
    assert all(r["kv_cached_tokens"] > 0 for r in results)  # the rollouts ran on CachedGenerate
    assert results[0]["padded_prompts"] == STEPS * 3 * G and results[1]["padded_prompts"] == 0
    assert results[0]["global_step"] == results[1]["global_step"] == STEPS
    assert all(r["distributed"] == ["MULTI_CPU", 2, "gloo"] for r in results)
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["process_index"] for r in records) == [0] * 2 * STEPS + [1] * 2 * STEPS  # gathered on rank 0


def test_dynamic_sampling_rounds_are_joined_by_every_process(tiny_checkpoint, tmp_path):
    """Rank 0's group is always flat and is rolled out again; rank 1's may have signal and has nothing to redo, yet
    joins every round (generate calls stay equal: no hang), and training finishes."""
    _launch("ddp", "dynamic", tiny_checkpoint(), tmp_path, timeout=300)
    results = [json.loads((tmp_path / f"dynamic{r}.json").read_text()) for r in (0, 1)]
    assert results[0]["generate_calls"] == results[1]["generate_calls"]
    assert results[0]["global_step"] == results[1]["global_step"] == STEPS
    assert results[0]["first_tasks"] == ["flat", "flat"] and results[1]["first_tasks"] == ["coin", "coin"]
    assert all(f == 1.0 for f in results[0]["flat_first"])  # rank 0's own first draw: its flat group
    assert results[0]["resampled"] and all(n >= 2 for n in results[0]["resampled"])


def dynamic_main(checkpoint: str, out_dir: str) -> None:
    import gymnasium as gym
    from datasets import Dataset
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

    class CoinEnv(gym.Env):
        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.task = options["task_id"]
            return [{"role": "user", "content": "Say hi."}], {}

        def step(self, action):
            reward = float(self.np_random.integers(2)) if self.task == "coin" else 0.0
            return [], reward, True, False, {}

    args = MultiTurnGRPOConfig(
        output_dir=out_dir, per_device_train_batch_size=G, num_generations=G, max_steps=STEPS, learning_rate=1e-3,
        max_new_tokens_per_turn=4, max_episode_tokens=256, shuffle_dataset=False, report_to=[], use_cpu=True,
        save_strategy="no", activation_checkpointing=False, disable_tqdm=True, logging_steps=1, log_episodes_steps=0,
        dynamic_sampling=True, max_resample_rounds=2,
    )
    model = AutoModelForCausalLM.from_pretrained(checkpoint, attn_implementation="eager")
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=CoinEnv,
                                   train_dataset=Dataset.from_dict({"task_id": ["flat", "coin"]}),
                                   processing_class=AutoTokenizer.from_pretrained(checkpoint))
    first, run = [], trainer.rollout_worker.run

    def recorded(rows):  # the tasks of this rank's first draw, before any refill
        if not first:
            first.append([r["task_id"] for r in rows])
        return run(rows)

    trainer.rollout_worker.run = recorded
    trainer.train()
    rank, history = trainer.accelerator.process_index, trainer.state.log_history
    result = {"generate_calls": trainer.rollout_worker.generate_calls, "global_step": trainer.state.global_step,
              "first_tasks": first[0], "flat_first": [e["sampling/flat_groups_first"] for e in history
                                                      if "sampling/flat_groups_first" in e],
              "resampled": [e["sampling/resampled_episodes"] for e in history if "sampling/resampled_episodes" in e]}
    (Path(out_dir) / f"dynamic{rank}.json").write_text(json.dumps(result))


ROOT = Path(__file__).resolve().parents[1]
B, SCRIPTED_STEPS, SGD_LR, TOL = 4, 2, 0.1, 1e-5  # per-process batch of the 2-process runs (1 process: 2 * B)
LEARN_STEPS = 30


def _launch(setup: str, scenario: str, checkpoint, out_dir: Path, *rest, timeout: int) -> None:
    """Run this file as the training script: `single` (plain python), `ddp` or `fsdp2` (2 processes, CUDA hidden)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": "", "PYTHONPATH": str(ROOT)}
    launch = [sys.executable, "-m", "accelerate.commands.launch", "--num_processes", "2", "--mixed_precision", "no",
              "--main_process_port", str(_free_port())]
    if setup == "single":
        prefix = [sys.executable]
    elif setup == "ddp":
        prefix = launch + ["--multi_gpu", "--num_machines", "1", "--dynamo_backend", "no"]
    elif setup == "fsdp2":
        prefix = launch + ["--config_file", str(ROOT / "recipes/accelerate/fsdp2.yaml")]
        env["SINKFLEX_TEST_FSDP_ON_CPU"] = "1"
    else:
        raise ValueError(setup)
    out_dir.mkdir(parents=True, exist_ok=True)
    command = prefix + [__file__, SCRIPT_MARK, scenario, str(checkpoint), str(out_dir), *map(str, rest)]
    try:
        out = subprocess.run(command, env=env, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{setup} run did not finish in {exc.timeout} s (hang?)\n{exc.stderr}")
    assert out.returncode == 0, out.stderr[-4000:]


def _max_abs(tensors: dict) -> float:
    return max((t.abs().max().item() for t in tensors.values() if t is not None), default=0.0)


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys(), a.keys() ^ b.keys()
    assert all((a[k] is None) == (b[k] is None) for k in a)
    return max((a[k] - b[k]).abs().max().item() for k in a if a[k] is not None)


def _scripted_result(out_dir: Path, ranks: int) -> dict:
    import torch

    results = [json.loads((out_dir / f"rank{r}.json").read_text()) for r in range(ranks)]
    episodes = {(e["step"], e["position"]): e for r in results for e in r["episodes"]}
    assert len(episodes) == sum(len(r["episodes"]) for r in results) == SCRIPTED_STEPS * 2 * B  # no position twice
    for r, result in enumerate(results):  # rank r holds global positions r*b .. (r+1)*b - 1
        assert {e["position"] for e in result["episodes"]} == set(range(r * 2 * B // ranks, (r + 1) * 2 * B // ranks))
    logs = [e for e in results[0]["log_history"] if "loss" in e]
    tensors = {name: torch.load(out_dir / f"{name}.pt") for name in
               ["grads_1"] + [f"params_{s}" for s in range(SCRIPTED_STEPS + 1)]}
    return {"results": results, "episodes": episodes, "logs": logs, **tensors}


@pytest.fixture(scope="module")
def scripted_reference(tiny_checkpoint, tmp_path_factory):
    """One process, batch 2B: the run the 2-process ones must reproduce."""
    out = tmp_path_factory.mktemp("single")
    _launch("single", "scripted", tiny_checkpoint(), out, 2 * B, SCRIPTED_STEPS, "sgd", SGD_LR, timeout=170)
    ref = _scripted_result(out, 1)
    assert ref["results"][0]["distributed"] == ["NO", 1, None]
    # The scripted episodes are a real test case: uneven lengths and turns, rewards that differ inside groups.
    assert len({len(e["ids"]) for e in ref["episodes"].values()}) > 3
    assert len({e["turns"] for e in ref["episodes"].values()}) > 1
    assert all(log["frac_reward_zero_std"] == 0 and log["grad_norm"] > 0.1 for log in ref["logs"])
    assert abs(ref["logs"][0]["loss"]) > 1e-2
    assert ref["logs"][0]["kl"] == 0 and ref["logs"][1]["kl"] > 1e-3  # step 2's loss depends on the reference model
    return ref


@pytest.mark.slow
@pytest.mark.parametrize("setup", ["ddp", "fsdp2"])
def test_two_processes_reproduce_the_single_process_step(setup, scripted_reference, tiny_checkpoint, tmp_path):
    _launch(setup, "scripted", tiny_checkpoint(), tmp_path, B, SCRIPTED_STEPS, "sgd", SGD_LR, timeout=170)
    got, ref = _scripted_result(tmp_path, 2), scripted_reference
    expected = {"ddp": (["MULTI_CPU", 2, "gloo"], "Parameter"), "fsdp2": (["FSDP", 2, "gloo"], "DTensor")}[setup]
    assert all((r["distributed"], r["param_type"]) == expected for r in got["results"])
    # The same episodes at the same global positions: TRL's RepeatSampler gives rank r the r-th slice of B rows.
    assert got["episodes"].keys() == ref["episodes"].keys()
    for key, episode in ref["episodes"].items():
        assert {k: got["episodes"][key][k] for k in episode} == episode, key
    print(f"{setup}: loss {[log['loss'] for log in got['logs']]} vs single {[log['loss'] for log in ref['logs']]}")
    assert len(got["logs"]) == len(ref["logs"]) == SCRIPTED_STEPS
    assert abs(got["logs"][0]["loss"] - ref["logs"][0]["loss"]) < TOL
    assert abs(got["logs"][1]["loss"] - ref["logs"][1]["loss"]) < TOL  # with a non-zero KL to the reference model
    assert abs(got["logs"][0]["grad_norm"] - ref["logs"][0]["grad_norm"]) < TOL * ref["logs"][0]["grad_norm"]
    assert _max_diff(got["params_0"], ref["params_0"]) == 0.0  # same start
    grad_diff = _max_diff(got["grads_1"], ref["grads_1"])
    moved = _max_diff(ref["params_1"], ref["params_0"])
    diffs = [_max_diff(got[f"params_{s}"], ref[f"params_{s}"]) for s in range(1, SCRIPTED_STEPS + 1)]
    print(f"{setup}: max |grad - single| {grad_diff:.2e} (max |grad| {_max_abs(ref['grads_1']):.3f}); "
          f"max |param - single| after steps 1..{SCRIPTED_STEPS}: {[f'{d:.2e}' for d in diffs]} "
          f"(step 1 moved the parameters by up to {moved:.3f})")
    assert _max_abs(got["grads_1"]) > 0.01 and moved > 100 * TOL  # real, non-zero gradients and updates
    assert grad_diff < TOL * _max_abs(ref["grads_1"])
    assert all(d < TOL for d in diffs)


@pytest.mark.slow
@pytest.mark.parametrize("setup", ["ddp", "fsdp2"])
def test_two_processes_learn_the_toy_task(setup, tiny_checkpoint, tmp_path):
    _launch(setup, "learn", tiny_checkpoint(), tmp_path, 8, LEARN_STEPS, timeout=170)
    result = json.loads((tmp_path / "learn.json").read_text())
    curve = result["curve"]
    print(f"{setup} ({result['distributed']}, {result['param_type']}) reward over {len(curve)} steps "
          f"({result['seconds']:.0f} s):", " ".join(f"{r:.2f}" for r in curve))
    assert [result["distributed"], result["param_type"]] == {"ddp": [["MULTI_CPU", 2], "Parameter"],
                                                             "fsdp2": [["FSDP", 2], "DTensor"]}[setup]
    assert len(curve) == LEARN_STEPS
    first, last = sum(curve[:5]) / 5, sum(curve[-5:]) / 5
    assert first < 0.3 and last > 0.8 and last > 2 * first, curve


def main(checkpoint: str, out_dir: str) -> None:
    import gymnasium as gym
    import torch
    from datasets import Dataset
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

    class TurnsEnv(gym.Env):
        def reset(self, *, seed=None, options=None):
            self.left = int(options["task_id"].split("-")[1])
            return [{"role": "user", "content": "Talk to me."}], {}

        def step(self, action):
            self.left -= 1
            done = self.left == 0
            return [{"role": "user", "content": "More."}], float(done) * len(str(action)) / 100, done, False, {}

    args = MultiTurnGRPOConfig(
        output_dir=out_dir, per_device_train_batch_size=G, num_generations=G, max_steps=STEPS, learning_rate=1e-3,
        max_new_tokens_per_turn=4, max_episode_tokens=256, turn_truncation="continue", shuffle_dataset=False,
        report_to=[], use_cpu=True, save_strategy="no", activation_checkpointing=False, disable_tqdm=True,
        logging_steps=1, log_episodes_steps=1, kv_cache_min_prompt_tokens=0,  # KV-cached generate at any length
    )
    model = AutoModelForCausalLM.from_pretrained(checkpoint, attn_implementation="eager")
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=TurnsEnv,
                                   train_dataset=Dataset.from_dict({"task_id": ["n-1", "n-4"]}),
                                   processing_class=AutoTokenizer.from_pretrained(checkpoint))
    trainer.train()
    worker, rank = trainer.rollout_worker, trainer.accelerator.process_index
    result = {"generate_calls": worker.generate_calls, "padded_prompts": worker.padded_prompts,
              "kv_cached_tokens": getattr(worker.generate, "processed_tokens", None),
              "turns": [e.turns for e in trainer.last_episodes], "global_step": trainer.state.global_step,
              "distributed": [str(trainer.accelerator.distributed_type).split(".")[-1],
                              trainer.accelerator.num_processes, torch.distributed.get_backend()]}
    (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(result))


# ---------------------------------------------------------------------------------------------------------------------
# Slow: 1 process vs 2 processes (DDP over gloo, FSDP2 over gloo) on the same scripted episodes, then real learning.
# ---------------------------------------------------------------------------------------------------------------------

SCRIPT_MARK = "--scenario"


def scripted_reply(position: int, turn: int, end_of_turn: int) -> list[int]:
    """The scripted policy: token ids that depend only on the episode's global batch position and the turn."""
    length = 1 + (3 * position + turn) % 4
    return [260 + (37 * position + 11 * turn + 5 * k) % 700 for k in range(length)] + [end_of_turn]


class ScriptedEnv:
    """1 or 2 turns, decided by the action's text; the final reward is a function of that text (so groups have
    different rewards, hence non-zero advantages)."""

    def reset(self, *, seed=None, options=None):
        self.turn = 0
        return [{"role": "user", "content": f"Task {options['task_id']}."}], {}

    def step(self, action):
        self.turn += 1
        text = str(action.get("content") or "")
        if self.turn == 1 + len(text) % 2:
            return [{"role": "user", "content": "Done."}], sum(map(ord, text)) % 11 / 10, True, False, {}
        return [{"role": "user", "content": "Go on."}], 0.0, False, False, {}


def _full(t):
    import torch
    from torch.distributed.tensor import DTensor

    return (t.full_tensor() if isinstance(t, DTensor) else t).detach().to("cpu", torch.float64).clone()


def enable_fsdp_on_cpu() -> None:
    """accelerate 1.16 turns an FSDP plugin into `DistributedType.FSDP` only for accelerator device types
    (MULTI_GPU/XPU/NPU/...): under MULTI_CPU it drops the plugin and silently runs DDP. Keep it (test only), so that
    `--config_file recipes/accelerate/fsdp2.yaml` with CUDA hidden really shards the model (DTensor parameters)."""
    from accelerate.state import AcceleratorState, PartialState
    from accelerate.utils import DistributedType

    init = AcceleratorState.__init__

    def patched(self, *args, fsdp_plugin=None, **kwargs):
        init(self, *args, fsdp_plugin=fsdp_plugin, **kwargs)
        if fsdp_plugin is not None and self.distributed_type == DistributedType.MULTI_CPU:
            self.distributed_type, self.fsdp_plugin = DistributedType.FSDP, fsdp_plugin
            PartialState._shared_state["distributed_type"] = DistributedType.FSDP  # as accelerate does on GPUs

    AcceleratorState.__init__ = patched


def scripted_main(checkpoint: str, out_dir: str, per_device_batch: int, steps: int, optim: str, lr: float) -> None:
    """Train `steps` steps on ScriptedEnv with the scripted policy; save (rank 0) the full parameters before the
    first step, the gradients the first optimizer step uses, the parameters after each step; every rank writes its
    episodes and per-step losses."""
    import torch
    from datasets import Dataset
    from transformers import AutoModelForCausalLM, AutoTokenizer, TrainerCallback

    from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

    out = Path(out_dir)
    args = MultiTurnGRPOConfig(
        output_dir=out_dir, per_device_train_batch_size=per_device_batch, num_generations=2, max_steps=steps,
        learning_rate=lr, lr_scheduler_type="constant", optim=optim, beta=0.1, max_new_tokens_per_turn=8,
        max_episode_tokens=256, turn_truncation="continue", shuffle_dataset=False, seed=0, report_to=[],
        use_cpu=True, save_strategy="no", activation_checkpointing=False, disable_tqdm=True, logging_steps=1,
        log_episodes_steps=0,
    )
    model = AutoModelForCausalLM.from_pretrained(checkpoint, attn_implementation="eager", dtype=torch.float32)
    tasks = Dataset.from_dict({"task_id": [f"t{i}" for i in range(64)]})
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=ScriptedEnv, train_dataset=tasks,
                                   processing_class=AutoTokenizer.from_pretrained(checkpoint))
    acc, worker = trainer.accelerator, trainer.rollout_worker
    rank, eot = acc.process_index, trainer.renderer.end_of_turn_ids[0]
    positions: dict[int, int] = {}
    episodes_log: list[dict] = []
    losses: list[float] = []

    reset = worker._reset

    def tagged_reset(episodes, envs):  # global position = rank * per_device_batch + local index
        positions.clear()
        positions.update({id(e): rank * len(episodes) + i for i, e in enumerate(episodes)})
        reset(episodes, envs)

    def scripted_generate(prompts):
        live = worker.live
        return [scripted_reply(positions[id(live[i])], live[i].turns, eot) if i < len(live) else [eot]
                for i in range(len(prompts))], None

    worker._reset, worker.generate = tagged_reset, scripted_generate

    run = worker.run

    def logged_run(rows):
        episodes = run(rows)
        episodes_log.extend({"step": trainer.state.global_step, "position": positions[id(e)],
                             "task_id": e.row["task_id"], "ids": e.token_ids, "mask": e.env_mask,
                             "reward": e.reward, "turns": e.turns} for e in episodes)
        return episodes

    worker.run = logged_run

    compute_loss = trainer.compute_loss

    def recorded_loss(*a, **k):
        loss = compute_loss(*a, **k)
        losses.append(loss.item())
        return loss

    trainer.compute_loss = recorded_loss

    def named_params():
        return acc.unwrap_model(trainer.model).named_parameters()

    class Snapshots(TrainerCallback):
        def on_train_begin(self, args, state, control, **kwargs):
            params = {n: _full(p) for n, p in named_params()}
            if rank == 0:
                torch.save(params, out / "params_0.pt")

        def on_pre_optimizer_step(self, args, state, control, **kwargs):
            if state.global_step == 0:
                grads = {n: None if p.grad is None else _full(p.grad) for n, p in named_params()}
                if rank == 0:
                    torch.save(grads, out / "grads_1.pt")

        def on_step_end(self, args, state, control, **kwargs):
            params = {n: _full(p) for n, p in named_params()}
            if rank == 0:
                torch.save(params, out / f"params_{state.global_step}.pt")

    trainer.add_callback(Snapshots())
    trainer.train()
    logs = [{k: v for k, v in e.items() if isinstance(v, (int, float))} for e in trainer.state.log_history]
    result = {"losses": losses, "log_history": logs, "episodes": episodes_log,
              "distributed": [str(acc.distributed_type).split(".")[-1], acc.num_processes,
                              torch.distributed.get_backend() if acc.num_processes > 1 else None],
              "param_type": type(next(iter(trainer.model.parameters()))).__name__}
    (out / f"rank{rank}.json").write_text(json.dumps(result))


def learn_main(checkpoint: str, out_dir: str, per_device_batch: int, steps: int) -> None:
    """Real sampling on envs.ToyToolEnv (tool schema left out of the prompt, as in test_trainer_learning.py); rank 0
    writes the per-step mean episode reward (over both ranks) and the distributed setup."""
    import time

    import gymnasium as gym
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    import envs
    from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

    class NoTools(gym.Wrapper):
        def reset(self, **kwargs):
            observation, info = self.env.reset(**kwargs)
            return observation, {**info, "tools": None}

    args = MultiTurnGRPOConfig(
        output_dir=out_dir, per_device_train_batch_size=per_device_batch, num_generations=8, max_steps=steps,
        learning_rate=2e-2, lr_scheduler_type="constant", max_new_tokens_per_turn=4, max_episode_tokens=512,
        turn_truncation="continue", seed=0, report_to=[], use_cpu=True, logging_steps=1, save_strategy="no",
        activation_checkpointing=False, disable_tqdm=True, log_episodes_steps=0,
    )
    model = AutoModelForCausalLM.from_pretrained(checkpoint, attn_implementation="eager", dtype=torch.float32)
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=lambda: NoTools(envs.ToyToolEnv()),
                                   train_dataset=envs.toy_tasks(64), processing_class=AutoTokenizer.from_pretrained(checkpoint))
    start = time.perf_counter()
    trainer.train()
    acc = trainer.accelerator
    history = trainer.state.log_history
    result = {"curve": [e["episode/reward_mean"] for e in history if "episode/reward_mean" in e],
              "grad_norm": [e["grad_norm"] for e in history if "grad_norm" in e],
              "seconds": time.perf_counter() - start,
              "distributed": [str(acc.distributed_type).split(".")[-1], acc.num_processes],
              "param_type": type(next(iter(trainer.model.parameters()))).__name__}
    if acc.is_main_process:
        (Path(out_dir) / "learn.json").write_text(json.dumps(result))


if __name__ == "__main__":
    import modeling_sinkmoe  # noqa: F401  (registers the sinkmoe model type)

    if os.environ.get("SINKFLEX_TEST_FSDP_ON_CPU") == "1":
        enable_fsdp_on_cpu()
    if sys.argv[1] == SCRIPT_MARK and sys.argv[2] == "scripted":
        scripted_main(sys.argv[3], sys.argv[4], int(sys.argv[5]), int(sys.argv[6]), sys.argv[7], float(sys.argv[8]))
    elif sys.argv[1] == SCRIPT_MARK and sys.argv[2] == "dynamic":
        dynamic_main(sys.argv[3], sys.argv[4])
    elif sys.argv[1] == SCRIPT_MARK and sys.argv[2] == "learn":
        learn_main(sys.argv[3], sys.argv[4], int(sys.argv[5]), int(sys.argv[6]))
    else:
        main(sys.argv[1], sys.argv[2])
    sys.path.insert(0, str(ROOT / "recipes"))
    from recipe_base import end_distributed

    end_distributed()  # as the recipes end: else gloo's threads may abort the process at exit
