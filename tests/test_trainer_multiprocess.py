"""Two CPU processes (gloo, DDP) under `accelerate launch`, where one rank's episodes last 1 turn and the other's 4:
both ranks make the same number of generate calls with the same batch size, and training finishes (no hang).

The test launches this file as the training script; a timeout turns a hang into a failure. `accelerate launch --cpu`
starts one process and leaves more to MPI, so the launch goes through `--multi_gpu` (torchrun) with every GPU hidden:
accelerate then runs MULTI_CPU over gloo, which the script checks.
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
    assert results[0]["padded_prompts"] == STEPS * 3 * G and results[1]["padded_prompts"] == 0
    assert results[0]["global_step"] == results[1]["global_step"] == STEPS
    assert all(r["distributed"] == ["MULTI_CPU", 2, "gloo"] for r in results)
    records = [json.loads(line) for line in (tmp_path / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["process_index"] for r in records) == [0] * 2 * STEPS + [1] * 2 * STEPS  # gathered on rank 0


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
        logging_steps=1, log_episodes_steps=1,
    )
    model = AutoModelForCausalLM.from_pretrained(checkpoint, attn_implementation="eager")
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=TurnsEnv,
                                   train_dataset=Dataset.from_dict({"task_id": ["n-1", "n-4"]}),
                                   processing_class=AutoTokenizer.from_pretrained(checkpoint))
    trainer.train()
    worker, rank = trainer.rollout_worker, trainer.accelerator.process_index
    result = {"generate_calls": worker.generate_calls, "padded_prompts": worker.padded_prompts,
              "turns": [e.turns for e in trainer.last_episodes], "global_step": trainer.state.global_step,
              "distributed": [str(trainer.accelerator.distributed_type).split(".")[-1],
                              trainer.accelerator.num_processes, torch.distributed.get_backend()]}
    (Path(out_dir) / f"rank{rank}.json").write_text(json.dumps(result))


if __name__ == "__main__":
    import modeling_sinkmoe  # noqa: F401  (registers the sinkmoe model type)

    main(sys.argv[1], sys.argv[2])
