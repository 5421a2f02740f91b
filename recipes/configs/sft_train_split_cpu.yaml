# SFT of the tiny SinkMoe on one expert episode of every retail train task tau2 ships (74), eight episodes a step on
# packed, prefix-shared rows (trainer.PackedSFTTrainer): the ~7K-token policy prompt the eight share is computed once
# per step instead of eight times. The same loss as unpacked SFT of the same batches (tests/test_packed_sft.py).
#     python recipes/sft_warmstart.py --config recipes/configs/sft_train_split_cpu.yaml
model_name_or_path: null            # null = a random-init SinkMoe of base_size, built offline
base_size: small
attn_implementation: sink_flex
dtype: float32

domain: retail
split: train                        # every task of tau2's train split
env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: scripted}
pack_episodes: true
max_packed_tokens: null             # one prefix tree per step

output_dir: outputs/sft-retail-train-split
use_cpu: true
bf16: false
activation_checkpointing: false
seed: 0
max_length: null                    # episodes are 7K-20K tokens; never truncate them
max_steps: 460                      # ~50 passes over the 74 episodes, as the default warm start makes over its six
learning_rate: 3.0e-3
lr_scheduler_type: cosine
warmup_steps: 10
per_device_train_batch_size: 8
gradient_accumulation_steps: 1
logging_steps: 10
save_strategy: "no"
report_to: none
