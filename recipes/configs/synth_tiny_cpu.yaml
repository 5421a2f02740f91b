# GRPO on synthesized retail tasks (envs/synth.py): the first 200 of the synth-train tasks (seed 0) the synthesized
# warm start was SFT-ed on (configs/sft_synth_cpu.yaml, built into the cache folder on first use; 12 rounds draw 24
# of them), evaluated on synth-test: the same intents for customers and orders the policy never saw. The budgets
# fit the expert episodes of synth-train tasks with up to two writes (12 agent turns, 14.1K tokens with the tiny
# tokenizer; a test checks it); longer ones are truncated.
#     accelerate launch recipes/grpo_retail.py --config recipes/configs/synth_tiny_cpu.yaml
model_name_or_path: null            # null = the result of warm_start_config (cache folder)
warm_start_config: sft_synth_cpu.yaml
attn_implementation: sink_flex
dtype: float32

domain: retail
train_split: synth-train
num_train_tasks: 200
eval_split: synth-test
num_eval_tasks: 16
task_seed: 0

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}
max_turns: 12
max_new_tokens_per_turn: 160        # their longest expert turn is 125 tokens
max_episode_tokens: 15360
mask_truncated_episodes: true

output_dir: outputs/grpo-synth-tiny
use_cpu: true
bf16: false
gradient_checkpointing: false
seed: 0
max_steps: 72
num_iterations: 6
learning_rate: 1.0e-4
lr_scheduler_type: constant
per_device_train_batch_size: 16     # 2 tasks x 8 rollouts per round
gradient_accumulation_steps: 1
num_generations: 8
per_device_eval_batch_size: 16
num_generations_eval: 1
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
