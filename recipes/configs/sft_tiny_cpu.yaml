# The default of `python recipes/sft_warmstart.py`, and the warm start of the GRPO default (configs/tiny_cpu.yaml):
# SFT of a random-init "small" SinkMoe (707K parameters) on one expert episode of each of the six retail train tasks
# the GRPO default trains on; three of them need two writes. Loss on the agent's tokens only; sink_flex attention;
# CPU, fp32, about 8 minutes on 2 cores.
model_name_or_path: null            # null = a random-init SinkMoe of base_size, built offline
base_size: small
attn_implementation: sink_flex
dtype: float32

domain: retail
split: train
task_ids: ["113", "76", "81", "105", "88", "85"]
env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}

output_dir: outputs/sft-retail-tiny
use_cpu: true
bf16: false
activation_checkpointing: false
seed: 0
max_length: null                    # episodes are ~8-9K tokens; never truncate them
max_steps: 300
learning_rate: 3.0e-3
lr_scheduler_type: cosine
warmup_steps: 10
per_device_train_batch_size: 1
gradient_accumulation_steps: 1
logging_steps: 10
save_strategy: "no"
report_to: none
