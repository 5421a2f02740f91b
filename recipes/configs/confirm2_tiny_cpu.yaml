# The second pre-registered confirmation of the default GRPO config (configs/tiny_cpu.yaml), on six retail train
# tasks that no tuning touched: the first confirmation's rule applied again, among the train tasks other than the
# default's six and the first confirmation's six. One write: 84 (return), 93 (exchange), 82 (return); two writes:
# 72 (address + items), 92 (two returns), 91 (return + exchange). Their expert episodes take 4-6 agent turns of at
# most 123 tokens and 8.3K-9.4K tokens in all, so the first confirmation's budgets fit unchanged. The warm start is
# SFT-ed on one expert episode of each (configs/sft_confirm2_tiny_cpu.yaml). README: "The next confirmation".
#     python benchmarks/learning_study.py --config recipes/configs/confirm2_tiny_cpu.yaml --episodes 96 ...
model_name_or_path: null            # null = the result of warm_start_config (cache folder)
warm_start_config: sft_confirm2_tiny_cpu.yaml
attn_implementation: sink_flex
dtype: float32

domain: retail
task_ids: ["84", "93", "82", "72", "92", "91"]
eval_task_ids: ["84", "93", "82", "72", "92", "91"]

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}
max_turns: 8                        # expert episodes of these tasks take 4-6 agent turns
max_new_tokens_per_turn: 160        # their longest expert turn is 130 tokens
max_episode_tokens: 10240           # their expert episodes are 8.2K-9.2K tokens
mask_truncated_episodes: true       # episodes cut by a budget (mostly garbage) carry no loss, only their reward 0
dynamic_sampling: true              # a group whose 8 rewards are all equal is rolled out again on another task,
max_resample_rounds: 2              # up to twice (tasks drawn by how often their groups had signal)

output_dir: outputs/grpo-confirm2-tiny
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
per_device_eval_batch_size: 96     # 6 tasks x 16 sampled episodes
num_generations_eval: 16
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
