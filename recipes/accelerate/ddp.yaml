# Data parallel on one node: each GPU holds the whole model; rollouts are split across ranks. 8 processes = 8 GPUs
# (`accelerate launch --num_processes N` for another count); a vLLM server (policy or user) needs GPUs beyond them.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
gpu_ids: all
mixed_precision: bf16
num_machines: 1
num_processes: 8
machine_rank: 0
rdzv_backend: static
same_network: true
use_cpu: false
