"""Learning test: the tiny random-init SinkMoe, trained by MultiTurnGRPOTrainer on envs' ToyToolEnv, goes from a mean
episode reward below 0.3 to above 0.8 on CPU with a fixed seed, and stays there.

The env is ToyToolEnv as shipped (keyword reward with near-miss credit, a retry turn at half reward); the wrapper
only leaves the tool schema out of the prompt, which makes it 5x shorter (about 55 instead of 320 tokens) and the
test 5x faster. It runs with eager and with sink_flex attention (on CPU its fused causal path: the prompts are
shorter than the sliding window).

lr 1e-2, chosen so that a kernel change is judged by its numerics rather than by chaos in one run (at the earlier
lr 2e-2 sink_flex's curve collapsed to 0.1 at step 48 and recovered). Measured with lr 1e-2, seeds 0, 1 and 2, both
backends (fp32, one thread): the 5-step mean first exceeds 0.8 at step 50, 28 and 26, never falls below 0.85 after,
and the last 5 steps average 1.00 in all six runs; eager and sink_flex curves agree within 0.03 at every step. The test
runs seed 1, whose 5-step mean passes 0.8 at step 28, for 45 steps: the criteria (the last 5-step mean above 0.8,
the first reward below 0.3) hold with a margin of 17 steps, so a kernel that learns somewhat slower still passes and
one that does not learn fails.
"""

import time

import gymnasium as gym
import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer

import envs
from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer

MAX_STEPS = 45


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
        learning_rate=1e-2, lr_scheduler_type="constant", max_new_tokens_per_turn=4, max_episode_tokens=512,
        turn_truncation="continue", seed=1, report_to=[], use_cpu=True, logging_steps=1, save_strategy="no",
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
    assert windows[-1] > 0.8, curve  # learned the task, and kept it to the end
    assert seconds < 240  # generous for shared cores; 18-46 s measured
