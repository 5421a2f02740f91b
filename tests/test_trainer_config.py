"""`MultiTurnGRPOConfig` and the GRPOConfig fields it inherits: each one keeps its TRL meaning or is refused when set,
with one ValueError naming every refused field and what to use instead."""

import dataclasses

import pytest
from transformers import TrainingArguments
from trl import GRPOConfig

from trainer import MultiTurnGRPOConfig
from trainer.config import KEPT_GRPO_FIELDS, REFUSED_GRPO_FIELDS

GRPO_ONLY = {f.name for f in dataclasses.fields(GRPOConfig)} - {f.name for f in dataclasses.fields(TrainingArguments)}
TRL_DEFAULTS = {f.name: f.default for f in dataclasses.fields(GRPOConfig)}
# A value other than TRL's default, of the field's type, for every refused field.
SET = {"max_completion_length": 16, "mask_truncated_completions": True, "max_tool_calling_iterations": 3,
       "cache_implementation": "static"}


def config(tmp_path, **settings):
    return MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True, **settings)


def test_every_grpo_field_is_classified_once():
    kept, refused = set(KEPT_GRPO_FIELDS), set(REFUSED_GRPO_FIELDS)
    assert len(kept) == len(KEPT_GRPO_FIELDS), "a field is listed twice in KEPT_GRPO_FIELDS"
    assert not kept & refused, f"kept and refused: {sorted(kept & refused)}"
    assert not GRPO_ONLY - kept - refused, f"GRPOConfig fields to classify: {sorted(GRPO_ONLY - kept - refused)}"
    assert not (kept | refused) - GRPO_ONLY, f"not GRPOConfig fields: {sorted((kept | refused) - GRPO_ONLY)}"
    assert set(SET) == refused and all(SET[name] != TRL_DEFAULTS[name] for name in SET)


@pytest.mark.parametrize("name", sorted(REFUSED_GRPO_FIELDS))
def test_a_refused_field_set_is_an_error_naming_it(name, tmp_path):
    with pytest.raises(ValueError, match=f"{name}={SET[name]!r}") as error:
        config(tmp_path, **{name: SET[name]})
    assert REFUSED_GRPO_FIELDS[name] in str(error.value)


def test_max_completion_length_is_refused_but_our_own_value_passes(tmp_path):
    with pytest.raises(ValueError, match="max_completion_length=16 .*use max_new_tokens_per_turn"):
        config(tmp_path, max_completion_length=16)
    default = config(tmp_path)
    assert default.max_completion_length == default.max_new_tokens_per_turn == 256
    assert config(tmp_path, max_completion_length=TRL_DEFAULTS["max_completion_length"]).max_completion_length == 256
    args = config(tmp_path, max_new_tokens_per_turn=32)
    # A copy carries max_completion_length=32. (TRL refuses generation_batch_size and steps_per_generation together,
    # and its __post_init__ sets both, so a copy of any GRPOConfig resets one of them.)
    copy = dataclasses.replace(args, learning_rate=1e-5, generation_batch_size=None)
    assert (copy.learning_rate, copy.max_completion_length, copy.max_new_tokens_per_turn) == (1e-5, 32, 32)
    own = {f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.init and f.name != "steps_per_generation"}
    assert MultiTurnGRPOConfig(**own).max_completion_length == 32


def test_cache_implementation_is_taken_without_the_rollout_kv_cache(tmp_path):
    assert config(tmp_path, cache_implementation="static", rollout_kv_cache=False).cache_implementation == "static"


def test_all_refused_fields_are_named_in_one_error(tmp_path):
    with pytest.raises(ValueError) as error:
        config(tmp_path, max_completion_length=16, mask_truncated_completions=True)
    message = str(error.value)
    assert "max_completion_length=16" in message and "mask_truncated_completions=True" in message
    assert "mask_truncated_episodes" in message and len(message.splitlines()) == 1  # recipes show the first line


def test_the_rollout_budget_is_one_typed_validated_object(tmp_path):
    """The config's budget fields become one `RolloutBudget`; its checks are the config's; `RolloutWorker` takes
    nothing else."""
    from trainer.budget import RolloutBudget
    from trainer.rollout import RolloutWorker

    args = MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True, max_turns=5,
                               max_new_tokens_per_turn=32, max_episode_tokens=512, env_workers=3)
    assert args.rollout_budget == RolloutBudget(5, 32, 512, "end", 120.0, 3)
    for bad, message in (({"max_turns": 0}, "max_turns must be >= 1"),
                         ({"max_new_tokens_per_turn": 512, "max_episode_tokens": 512}, "must be below"),
                         ({"turn_truncation": "later"}, "turn_truncation must be one of")):
        with pytest.raises(ValueError, match=message):
            MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True, **bad)
        with pytest.raises(ValueError, match=message):
            dataclasses.replace(RolloutBudget(), **bad)
    with pytest.raises(TypeError, match="takes a RolloutBudget"):
        RolloutWorker(lambda: None, None, None, args)


def test_the_turn_limit_is_set_once_and_reaches_the_tau2_envs(tmp_path):
    """SinkFlex's tau2 envs get the budget's max_turns as their own turn limit; setting it in env_kwargs too is an
    error; other envs' kwargs are left alone."""
    import envs  # noqa: F401  (registers the ids)
    from trainer.budget import RolloutBudget

    budget = RolloutBudget(max_turns=6)
    assert budget.env_kwargs("SinkFlex/Tau2Retail-v0", {"user": "scripted"}) == {"user": "scripted", "max_turns": 6}
    assert budget.env_kwargs("SinkFlex/ToyTool-v0", {"max_turns": 2}) == {"max_turns": 2}
    assert budget.env_factory("SinkFlex/Tau2Retail-v0", {"user": "scripted"})().unwrapped.max_turns == 6
    with pytest.raises(ValueError, match="set it once"):
        budget.env_kwargs("SinkFlex/Tau2Telecom-v0", {"max_turns": 6})
    with pytest.raises(ValueError, match="set it once"):
        MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True, env_id="SinkFlex/Tau2Retail-v0",
                            env_kwargs={"max_turns": 30}, max_turns=30)
