"""Multi-turn GRPO for tool-using agents on Gymnasium chat environments (tau2-bench first).

Public API: `MultiTurnGRPOTrainer`, `MultiTurnGRPOConfig`, `RolloutBudget`, `PackedSFTTrainer`, `Episode`,
`env_reward`. Modules: `config` (env and logging settings, the paper's loss defaults), `budget` (every bound of a
rollout, one typed object), `rollout` (the agent loop), `sampling` (dynamic sampling of training groups),
`rendering` (token-in/token-out chat rendering and action parsing), `episode` (token/mask bookkeeping), `metrics`
(episode metrics, JSONL), `packing` (padding-free, prefix-shared forwards), `sft` (SFT on them), `adapter` (every
use of TRL internals). The environments live in `envs/`; attention is reached through `modeling_sinkmoe.sink_flex`.
"""

from trainer.budget import RolloutBudget
from trainer.config import MultiTurnGRPOConfig
from trainer.episode import Episode
from trainer.sft import PackedSFTTrainer
from trainer.trainer import MultiTurnGRPOTrainer, env_reward

__all__ = ["Episode", "MultiTurnGRPOConfig", "MultiTurnGRPOTrainer", "PackedSFTTrainer", "RolloutBudget", "env_reward"]
