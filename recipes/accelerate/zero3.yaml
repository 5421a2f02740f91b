# DeepSpeed ZeRO-3: parameters partitioned across ranks; 16-bit weights gathered on save for from_pretrained.
# Needs deepspeed (the project's gpu extra). 8 processes = 8 GPUs on one node (`accelerate launch --num_processes N`
# for another count); a vLLM server (policy or user) needs GPUs beyond them.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  deepspeed_multinode_launcher: standard
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: true
  zero3_save_16bit_model: true
  zero_stage: 3
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false
