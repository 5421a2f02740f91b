# The default of `accelerate launch recipes/grpo_retail.py`: GRPO on four tau2 retail train tasks, starting from the
# tiny SinkMoe warm-started by SFT on expert episodes of six (built offline into the cache folder on first use, from
# configs/sft_tiny_cpu.yaml), sink_flex attention, tau2's scripted user, tools and grader. Three of the four need
# two writes (113, 76, 81), one needs one (88). The warm start's other two tasks (105, 85) are left out: sampled, it
# solves them 0-18% of the time, so their groups are mostly all-zero and carry no GRPO signal. The reward on the
# four tasks, sampled at temperature 1, is evaluated before the first step and after the last.
model_name_or_path: null            # null = the warm-started tiny SinkMoe (cache folder)
attn_implementation: sink_flex
dtype: float32

domain: retail
task_ids: ["113", "76", "81", "88"]
eval_task_ids: ["113", "76", "81", "88"]

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}
max_turns: 8                        # expert episodes of these tasks take 4-6 agent turns
max_new_tokens_per_turn: 160        # their longest expert turn is 132 tokens
max_episode_tokens: 10240           # their expert episodes are 7.7K-9.0K tokens
mask_truncated_episodes: true       # episodes cut by a budget (mostly garbage) carry no loss, only their reward 0
dynamic_sampling: true              # a group whose 8 rewards are all equal is rolled out again on another task,
max_resample_rounds: 2              # up to twice (tasks drawn by how often their groups had signal)
oversample_groups: 0                # extra groups beside each batch: measured slower here (README), so none

output_dir: outputs/grpo-retail-tiny
use_cpu: true
bf16: false
gradient_checkpointing: false      # tiny model: recomputing activations costs more time than the memory it saves
seed: 0
max_steps: 72                       # optimizer steps: 12 rounds of rollouts, each used for num_iterations updates
num_iterations: 6                   # PPO-style reuse of each batch under the clipped ratio; in 5-seed studies
                                    # 2, 4 and 6 updates a round raised the reward by +0.08, +0.10 and +0.16
learning_rate: 1.0e-4
lr_scheduler_type: constant
per_device_train_batch_size: 16     # 2 tasks x 8 rollouts per round
gradient_accumulation_steps: 1
num_generations: 8
per_device_eval_batch_size: 96     # one evaluation = 4 tasks x 24 sampled episodes (SE ~0.05 at p ~0.5), so a rise
num_generations_eval: 24            # of +0.16 is ~2.2 standard errors of the before -> after difference
beta: 0.0
temperature: 1.0
logging_steps: 1
eval_strategy: steps
eval_on_start: true
eval_steps: 72
save_strategy: steps
save_steps: 36
log_episodes_steps: 1
report_to: none
