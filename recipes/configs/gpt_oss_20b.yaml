# gpt-oss-20b (learned sinks, alternating sliding/full layers): bf16, LoRA on attention and expert projections,
# sink_flex, vLLM server generation, the user simulator on an OpenAI-compatible endpoint (e.g. a second vLLM).
#   trl vllm-serve --model openai/gpt-oss-20b --port 8000 &            # on its own GPU(s)
#   accelerate launch --config_file recipes/accelerate/fsdp2.yaml recipes/grpo_retail.py \
#       --config recipes/configs/gpt_oss_20b.yaml
model_name_or_path: openai/gpt-oss-20b
attn_implementation: sink_flex
dtype: bfloat16
use_peft: true
lora_r: 16
lora_alpha: 32
lora_dropout: 0.0                   # PEFT cannot apply dropout to LoRA on expert parameters
lora_target_modules: [q_proj, k_proj, v_proj, o_proj]
lora_target_parameters: [mlp.experts.gate_up_proj, mlp.experts.down_proj]

domain: retail
train_split: train
eval_split: test

env_id: SinkFlex/Tau2Retail-v0
env_kwargs: {user: openai, model: openai/gpt-oss-120b, api_base: "http://localhost:8001/v1", max_turns: 30}
max_turns: 30
max_new_tokens_per_turn: 2048
max_episode_tokens: 32768

output_dir: outputs/grpo-retail-gpt-oss-20b
bf16: true
activation_checkpointing: true
max_steps: 200
learning_rate: 1.0e-5
per_device_train_batch_size: 4
gradient_accumulation_steps: 8
num_generations: 8
per_device_eval_batch_size: 8
num_generations_eval: 1
beta: 0.01
temperature: 1.0
use_vllm: true
vllm_mode: server
vllm_server_host: localhost
vllm_server_port: 8000
logging_steps: 1
eval_strategy: steps
eval_steps: 20
save_strategy: steps
save_steps: 20
log_episodes_steps: 10
report_to: none
