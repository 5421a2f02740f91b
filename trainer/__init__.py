"""Multi-turn GRPO for tool-using agents on Gymnasium chat environments (tau2-bench first).

Public API: `MultiTurnGRPOTrainer`, `MultiTurnGRPOConfig`, `Episode`, `env_reward`. Modules: `config` (budgets, env
and logging settings, the paper's loss defaults), `rollout` (the agent loop), `rendering` (token-in/token-out chat
rendering and action parsing), `episode` (token/mask bookkeeping), `metrics` (episode metrics, JSONL), `adapter`
(every use of TRL internals). The environments live in `envs/`, the model in `modeling_sinkmoe/`.
"""

from trainer.config import MultiTurnGRPOConfig
from trainer.episode import Episode
from trainer.trainer import MultiTurnGRPOTrainer, env_reward

__all__ = ["Episode", "MultiTurnGRPOConfig", "MultiTurnGRPOTrainer", "env_reward"]
