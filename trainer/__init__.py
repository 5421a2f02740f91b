"""Multi-turn GRPO for tool-using agents on Gymnasium chat environments (tau2-bench first).

Public API: `MultiTurnGRPOTrainer`, `MultiTurnGRPOConfig`, `PackedSFTTrainer`, `Episode`, `env_reward`. Modules:
`config` (budgets, env and logging settings, the paper's loss defaults), `rollout` (the agent loop), `sampling`
(dynamic sampling of training groups), `rendering` (token-in/token-out chat rendering and action parsing), `episode`
(token/mask bookkeeping), `metrics` (episode metrics, JSONL), `packing` (padding-free, prefix-shared forwards),
`sft` (SFT on them), `adapter` (every use of TRL internals). The environments live in `envs/`, the model in `modeling_sinkmoe/`.
"""

from trainer.config import MultiTurnGRPOConfig
from trainer.episode import Episode
from trainer.sft import PackedSFTTrainer
from trainer.trainer import MultiTurnGRPOTrainer, env_reward

__all__ = ["Episode", "MultiTurnGRPOConfig", "MultiTurnGRPOTrainer", "PackedSFTTrainer", "env_reward"]
