# FSDP2 (accelerate >= 1.7): parameters, grads and optimizer state sharded; decoder layers wrapped by class
# (the model's `_no_split_modules`). Full state dict on save so checkpoints load with from_pretrained.
# 8 processes = 8 GPUs on one node (`accelerate launch --num_processes N` for another count); a vLLM server (policy
# or user) needs GPUs beyond them.
compute_environment: LOCAL_MACHINE
distributed_type: FSDP
fsdp_config:
  fsdp_version: 2
  fsdp_auto_wrap_policy: TRANSFORMER_BASED_WRAP
  fsdp_activation_checkpointing: false
  fsdp_cpu_ram_efficient_loading: true
  fsdp_offload_params: false
  fsdp_reshard_after_forward: true
  fsdp_state_dict_type: FULL_STATE_DICT
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false
