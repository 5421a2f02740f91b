# The default of `accelerate launch recipes/grpo_retail.py`: GRPO on six tau2 retail train tasks, starting from the
# tiny SinkMoe warm-started by SFT on their expert episodes (built offline into the cache folder on first use, from
# configs/sft_tiny_cpu.yaml), sink_flex attention, tau2's scripted user, tools and grader. Three of the six tasks
# need two writes (113, 76, 81), three need one (105, 88, 85). The reward on these tasks, sampled at temperature 1,
# is evaluated before the first step and after the last. About 10 minutes on 2 cores once the warm start is cached.
model_name_or_path: null            # null = the warm-started tiny SinkMoe (cache folder)
attn_implementation: sink_flex
dtype: float32

domain: retail
task_ids: ["113", "76", "81", "105", "88", "85"]
eval_task_ids: ["113", "76", "81", "105", "88", "85"]

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}
max_turns: 8                        # expert episodes of these tasks take 4-6 agent turns
max_new_tokens_per_turn: 160        # their longest expert turn is 132 tokens
max_episode_tokens: 10240           # their expert episodes are 7.7K-9.0K tokens
mask_truncated_episodes: true       # episodes cut by a budget (mostly garbage) carry no loss, only their reward 0

output_dir: outputs/grpo-retail-tiny
use_cpu: true
bf16: false
gradient_checkpointing: false      # tiny model: recomputing activations costs more time than the memory it saves
seed: 0
max_steps: 16
learning_rate: 1.0e-4
lr_scheduler_type: constant
per_device_train_batch_size: 8
gradient_accumulation_steps: 1
num_generations: 4
per_device_eval_batch_size: 24
num_generations_eval: 4
beta: 0.0
temperature: 1.0
logging_steps: 1
eval_strategy: steps
eval_on_start: true
eval_steps: 16
save_strategy: steps
save_steps: 8
log_episodes_steps: 1
report_to: none
