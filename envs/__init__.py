"""Gymnasium environments for tool-using chat agents: tau2-bench domains, a toy env, user simulators, an oracle.

``import envs`` registers these ids with Gymnasium (keyword arguments of ``gymnasium.make`` override the defaults):

- ``SinkFlex/Tau2Retail-v0``  -> ``Tau2Env(domain="retail", split="train", user="scripted")``
- ``SinkFlex/Tau2Airline-v0`` -> ``Tau2Env(domain="airline", split="train", user="scripted")``
- ``SinkFlex/Tau2Mock-v0``    -> ``Tau2Env(domain="mock", split="base", user="scripted")``
- ``SinkFlex/Tau2Telecom-v0`` -> ``Tau2Env(domain="telecom", split="train", user="scripted")`` (the user acts too)
- ``SinkFlex/ToyTool-v0``     -> ``ToyToolEnv()`` (no tau2; for learning tests)

Public API: ``Tau2Env``, ``ToyToolEnv``, ``load_tasks`` (tau2's splits and the synthesized ``synth-train`` /
``synth-test``), ``task_rows``, ``synthesize``, ``toy_tasks``, ``OracleAgent``, ``make_user`` and the user simulator
classes. tau2 (and through it litellm) is imported lazily, on first use of a tau2 name, so the
toy env stays dependency-free; ``LITELLM_LOCAL_MODEL_COST_MAP`` is set first so litellm never fetches its
model price map. This package does not train or generate; it leaves that to ``trainer/``.
"""

import importlib
import os

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

from loguru import logger  # noqa: E402

# tau2 logs every tool response at DEBUG level (and its registry and a missing .env at import): that floods
# stderr and costs time per step in rollouts. Silence only tau2's loggers, before any tau2 module is imported;
# ``loguru.logger.enable("tau2")`` turns them back on.
logger.disable("tau2")

from gymnasium.envs.registration import register, registry  # noqa: E402

from envs.toy import ToyToolEnv, toy_tasks  # noqa: E402

_LAZY = {
    "Tau2Env": "envs.tau2_env",
    "load_tasks": "envs.catalog",
    "task_rows": "envs.catalog",
    "synthesize": "envs.synth",
    "OracleAgent": "envs.oracle",
    "make_user": "envs.users",
    "UserSimulator": "envs.users",
    "ScriptedUser": "envs.users",
    "HFUser": "envs.users",
    "OpenAIUser": "envs.users",
    "UserSimulatorError": "envs.users",
}

ENV_IDS = {
    "SinkFlex/Tau2Retail-v0": ("envs.tau2_env:Tau2Env", {"domain": "retail", "split": "train", "user": "scripted"}),
    "SinkFlex/Tau2Airline-v0": ("envs.tau2_env:Tau2Env", {"domain": "airline", "split": "train", "user": "scripted"}),
    "SinkFlex/Tau2Mock-v0": ("envs.tau2_env:Tau2Env", {"domain": "mock", "split": "base", "user": "scripted"}),
    "SinkFlex/Tau2Telecom-v0": ("envs.tau2_env:Tau2Env", {"domain": "telecom", "split": "train", "user": "scripted"}),
    "SinkFlex/ToyTool-v0": ("envs.toy:ToyToolEnv", {}),
}

for _env_id, (_entry_point, _kwargs) in ENV_IDS.items():
    if _env_id not in registry:  # re-importing (e.g. importlib.reload) must not re-register
        register(id=_env_id, entry_point=_entry_point, kwargs=_kwargs)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


__all__ = ["ENV_IDS", "ToyToolEnv", "toy_tasks", *_LAZY]
