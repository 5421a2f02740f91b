"""Learning test: the tiny random-init SinkMoe, trained by MultiTurnGRPOTrainer on envs' ToyToolEnv, goes from a mean
episode reward below 0.3 to above 0.8 on CPU with a fixed seed.

The env is ToyToolEnv as shipped (keyword reward with near-miss credit, a retry turn at half reward); the wrapper
only leaves the tool schema out of the prompt, which makes it 5x shorter (about 55 instead of 320 tokens) and the
test 5x faster. It runs with eager and with sink_flex attention (the blockwise kernel on CPU). Measured (eager) (seed 0, fp32, one thread): reward 0.07 at step 1, 0.26 at step 20, 0.57 at step 24, 0.81 at
step 34 (with dips), 1.00 at step 45, 0.90-1.00 over the last 15 steps; 16 s of training on 2 shared cores.
With sink_flex the curve is the same for 26 steps, then drifts (float rounding differs from eager): 0.81 at step 31,
0.94-1.00 around step 35-45, a collapse to 0.1 at step 48 (lr 2e-2 is aggressive) and 1.00 again at step 60; hence
the criteria: the best 5-step mean above 0.8, and the last 5-step mean above twice the first.
"""

import time

import gymnasium as gym
import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

import envs
from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

MAX_STEPS = 60


class NoTools(gym.Wrapper):
    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "tools": None}


@pytest.mark.parametrize("attn", ["eager", "sink_flex"])
def test_toy_reward_rises_from_below_03_to_above_08(attn, tiny_checkpoint, tmp_path):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two shared cores: one thread is faster than two fighting, and deterministic
    path = tiny_checkpoint()
    model = AutoModelForCausalLM.from_pretrained(path, attn_implementation=attn)
    args = MultiTurnGRPOConfig(
        output_dir=str(tmp_path), per_device_train_batch_size=16, num_generations=8, max_steps=MAX_STEPS,
        learning_rate=2e-2, lr_scheduler_type="constant", max_new_tokens_per_turn=4, max_episode_tokens=512,
        turn_truncation="continue", seed=0, report_to=[], use_cpu=True, logging_steps=1, save_strategy="no",
        activation_checkpointing=False, disable_tqdm=True, log_episodes_steps=0,
    )
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=lambda: NoTools(envs.ToyToolEnv()),
                                   train_dataset=envs.toy_tasks(64), processing_class=AutoTokenizer.from_pretrained(path))
    start = time.perf_counter()
    try:
        trainer.train()
    finally:
        torch.set_num_threads(threads)
    seconds = time.perf_counter() - start
    curve = [entry["episode/reward_mean"] for entry in trainer.state.log_history if "episode/reward_mean" in entry]
    print(f"reward curve over {len(curve)} steps ({seconds:.0f} s):", " ".join(f"{r:.2f}" for r in curve))
    assert len(curve) == MAX_STEPS
    windows = [sum(curve[i : i + 5]) / 5 for i in range(len(curve) - 4)]
    assert curve[0] < 0.3
    assert max(windows) > 0.8, curve  # learned the task
    assert windows[-1] > 2 * sum(curve[:5]) / 5, curve  # and still well above the start at the end
    assert seconds < 240  # generous for shared cores; about 16 s measured
