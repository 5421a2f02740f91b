# One CPU process: the laptop default (`accelerate launch recipes/grpo_retail.py` uses it when no config is set up).
compute_environment: LOCAL_MACHINE
distributed_type: 'NO'
mixed_precision: 'no'
num_machines: 1
num_processes: 1
use_cpu: true
