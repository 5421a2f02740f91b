# SFT of a random-init "small" SinkMoe (707K parameters) on expert episodes of 600 synthesized retail tasks
# (synth-train, seed 0: envs/synth.py), one episode each, for 450 steps (each episode seen at most once). The
# held-out check is synth-test: the same intents, other customers and orders. Loss on the agent's tokens only;
# sink_flex; CPU, fp32.
#     python recipes/sft_warmstart.py --config recipes/configs/sft_synth_cpu.yaml --output_dir outputs/sft-synth
model_name_or_path: null            # null = a random-init SinkMoe of base_size, built offline
base_size: small
attn_implementation: sink_flex
dtype: float32

domain: retail
split: synth-train
num_tasks: 600
task_seed: 0
env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}

output_dir: outputs/sft-synth
use_cpu: true
bf16: false
activation_checkpointing: false
seed: 0
max_length: null                    # expert episodes are 7.8K-18K tokens; never truncate them
max_steps: 450
learning_rate: 3.0e-3
lr_scheduler_type: cosine
warmup_steps: 10
per_device_train_batch_size: 1
gradient_accumulation_steps: 1
logging_steps: 10
save_strategy: "no"
report_to: none
