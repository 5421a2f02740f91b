# GRPO on tau2 telecom, where the user acts too: the agent asks the user to toggle settings on their phone (the
# scripted user runs tau2's user tools when the agent names them) and tau2 grades the final device and line state
# with its environment assertions. The tiny random-init SinkMoe on CPU: a run of the whole dual-control loop, not a
# learning result (no telecom warm start yet, so every reward is 0). Four short train tasks; their expert episodes
# take 4-5 agent turns and 15.2K-15.4K tokens (the telecom policy alone is 14.8K tokens with the tiny tokenizer).
model_name_or_path: tiny            # the random-init tiny SinkMoe (cache folder)
attn_implementation: sink_flex
dtype: float32

domain: telecom
task_ids:
  - "[service_issue]airplane_mode_on|unseat_sim_card[PERSONA:None]"
  - "[mobile_data_issue]airplane_mode_on|data_mode_off[PERSONA:None]"
  - "[mobile_data_issue]airplane_mode_on|user_abroad_roaming_enabled_off[PERSONA:None]"
  - "[mms_issue]bad_network_preference|user_abroad_roaming_disabled_on[PERSONA:None]"
eval_split: test
num_eval_tasks: 2

env_id: SinkFlex/Tau2Telecom-v0
env_kwargs: {user: scripted}
max_turns: 8
max_new_tokens_per_turn: 64
max_episode_tokens: 16384
mask_truncated_episodes: true

output_dir: outputs/grpo-telecom-tiny
use_cpu: true
bf16: false
gradient_checkpointing: false
seed: 0
max_steps: 4
learning_rate: 1.0e-4
lr_scheduler_type: constant
per_device_train_batch_size: 4
gradient_accumulation_steps: 1
num_generations: 2
per_device_eval_batch_size: 2
num_generations_eval: 1
beta: 0.0
temperature: 1.0
logging_steps: 1
eval_strategy: steps
eval_on_start: true
eval_steps: 4
save_strategy: "no"
log_episodes_steps: 1
report_to: none
