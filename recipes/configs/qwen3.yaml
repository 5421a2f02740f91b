# Qwen3 (no attention sinks; sink_flex serves it as plain exact attention with sliding/full masks) on 8 GPUs with
# DDP or FSDP2, LoRA, vLLM colocated generation, the user simulator on an OpenAI-compatible endpoint.
#   accelerate launch --config_file recipes/accelerate/fsdp2.yaml recipes/grpo_retail.py --config recipes/configs/qwen3.yaml
model_name_or_path: Qwen/Qwen3-4B-Instruct-2507
attn_implementation: sink_flex
dtype: bfloat16
use_peft: true
lora_r: 32
lora_alpha: 64
lora_target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]

domain: retail
train_split: train
eval_split: test

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: openai, model: Qwen/Qwen3-32B, api_base: "http://localhost:8001/v1", max_turns: 30}
max_turns: 30
max_new_tokens_per_turn: 1024
max_episode_tokens: 32768

output_dir: outputs/grpo-retail-qwen3-4b
bf16: true
activation_checkpointing: true
max_steps: 200
learning_rate: 1.0e-5
per_device_train_batch_size: 8
gradient_accumulation_steps: 4
num_generations: 8
per_device_eval_batch_size: 8
num_generations_eval: 1
beta: 0.01
temperature: 1.0
use_vllm: true
vllm_mode: colocate
vllm_gpu_memory_utilization: 0.3
logging_steps: 1
eval_strategy: steps
eval_steps: 20
save_strategy: steps
save_steps: 20
log_episodes_steps: 10
report_to: none
