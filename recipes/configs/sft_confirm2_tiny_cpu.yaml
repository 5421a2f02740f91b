# The warm start of the second pre-registered confirmation (configs/confirm2_tiny_cpu.yaml): the default warm
# start's recipe (configs/sft_tiny_cpu.yaml) on one expert episode of each of its six tasks instead.
model_name_or_path: null            # null = a random-init SinkMoe of base_size, built offline
base_size: small
attn_implementation: sink_flex
dtype: float32

domain: retail
split: train
task_ids: ["84", "93", "82", "72", "92", "91"]
env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}

output_dir: outputs/sft-confirm2-tiny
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
