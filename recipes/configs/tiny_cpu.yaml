# The default of `accelerate launch recipes/grpo_retail.py`: the tiny random-init SinkMoe (built offline into the
# cache folder), sink_flex attention, the scripted user, retail train split, a handful of GRPO steps on CPU with
# validation on a slice of the test split. A few minutes on 2 cores. Rewards stay near 0: the model is random.
model_name_or_path: null            # null = the tiny SinkMoe checkpoint
attn_implementation: sink_flex
dtype: float32

domain: retail
train_split: train
eval_split: test
num_eval_tasks: 2

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted, max_turns: 6}
max_turns: 3
max_new_tokens_per_turn: 48
max_episode_tokens: 8192

output_dir: outputs/grpo-retail-tiny
use_cpu: true
bf16: false
seed: 0
max_steps: 8
learning_rate: 1.0e-4
per_device_train_batch_size: 4
gradient_accumulation_steps: 1
num_generations: 4
per_device_eval_batch_size: 2
num_generations_eval: 1
beta: 0.0
temperature: 1.0
logging_steps: 1
eval_strategy: steps
eval_steps: 4
save_strategy: steps
save_steps: 4
log_episodes_steps: 1
report_to: none
