"""MultiTurnGRPOTrainer end to end on CPU: construction checks, a toy run with metrics, eval and the episode log,
PEFT with a reference, the sink_flex backend, and a short run on the real tau2 retail env with the scripted user."""

import json

import gymnasium as gym
import pytest
import torch
from datasets import Dataset
from peft import LoraConfig
from transformers import AutoModelForCausalLM, AutoTokenizer, TrainerCallback
from trl.kernels import chunked_logprob

import envs
from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer, adapter
from trainer.trainer import EPISODES_FILE

FAST = {"report_to": [], "use_cpu": True, "save_strategy": "no", "activation_checkpointing": False,
        "disable_tqdm": True, "logging_steps": 1}


class NoTools(gym.Wrapper):
    """The toy env without its tool schema in the prompt (a 5x shorter prompt; the env still executes calls)."""

    def reset(self, **kwargs):
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "tools": None}


def toy_env():
    return NoTools(envs.ToyToolEnv())


class Logs(TrainerCallback):
    """What `report_to` integrations receive: every `on_log` dict."""

    def __init__(self):
        self.logs = []

    def on_log(self, args, state, control, logs=None, **kwargs):
        self.logs.append(dict(logs or {}))


def config(tmp_path, **overrides):
    settings = {"per_device_train_batch_size": 4, "num_generations": 2, "max_steps": 2, "learning_rate": 1e-3,
                "max_new_tokens_per_turn": 6, "max_episode_tokens": 512, "turn_truncation": "continue", **FAST}
    settings.update(overrides)
    return MultiTurnGRPOConfig(output_dir=str(tmp_path), **settings)


def load(tiny_checkpoint, arch="sinkmoe", attn="eager"):
    path = tiny_checkpoint(arch)
    return AutoModelForCausalLM.from_pretrained(path, attn_implementation=attn), AutoTokenizer.from_pretrained(path)


def test_construction_fails_fast(tiny_checkpoint, tmp_path):
    model, tok = load(tiny_checkpoint)
    with pytest.raises(ValueError, match="empty"):
        MultiTurnGRPOTrainer(model, config(tmp_path), env_factory=toy_env, train_dataset=envs.toy_tasks(0),
                             processing_class=tok)
    with pytest.raises(ValueError, match="env_factory"):
        MultiTurnGRPOTrainer(model, config(tmp_path), train_dataset=envs.toy_tasks(4), processing_class=tok)
    with pytest.raises(ValueError, match="train_dataset"):
        MultiTurnGRPOTrainer(model, config(tmp_path), env_factory=toy_env, processing_class=tok)
    with pytest.raises(ValueError, match="divisible by num_generations"):
        config(tmp_path, per_device_train_batch_size=3, num_generations=2)
    with pytest.raises(ValueError, match="max_new_tokens_per_turn"):
        config(tmp_path, max_new_tokens_per_turn=600, max_episode_tokens=512)
    with pytest.raises(TypeError, match="MultiTurnGRPOConfig"):
        from trl import GRPOConfig

        MultiTurnGRPOTrainer(model, GRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True),
                             env_factory=toy_env, train_dataset=envs.toy_tasks(4), processing_class=tok)

    def broken_factory():
        raise RuntimeError("no env for you")

    with pytest.raises(RuntimeError, match="no env for you"):
        MultiTurnGRPOTrainer(model, config(tmp_path), env_factory=broken_factory, train_dataset=envs.toy_tasks(4),
                             processing_class=tok)


def test_a_multi_process_launch_seen_as_one_process_is_refused(tiny_checkpoint, tmp_path, monkeypatch):
    model, tok = load(tiny_checkpoint)
    # torchrun's WORLD_SIZE, but no --use_cpu on a machine without GPUs: accelerate sets up a single process.
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(ValueError, match="--use_cpu true"):
        MultiTurnGRPOTrainer(model, config(tmp_path, use_cpu=False), env_factory=toy_env, train_dataset=envs.toy_tasks(4),
                             processing_class=tok)


def test_console_shows_one_line_per_step(tiny_checkpoint, tmp_path, capsys):
    model, tok = load(tiny_checkpoint)
    trainer = MultiTurnGRPOTrainer(model, config(tmp_path), env_factory=toy_env, train_dataset=envs.toy_tasks(4),
                                   processing_class=tok)
    capsys.readouterr()
    trainer.train()
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip()]
    steps = [line for line in lines if line.startswith("step ")]
    assert [line.split(" | ")[0] for line in steps] == ["step 1/2", "step 2/2"]
    assert all(" | reward " in line and " | rollout " in line and " | update " in line for line in steps)
    assert not any(line.lstrip().startswith("{") for line in lines)  # no metrics dict on screen


def test_trainers_fit_trls_lm_head_tile_to_the_vocabulary(tiny_checkpoint, tmp_path, monkeypatch):
    model, tok = load(tiny_checkpoint)
    vocab = model.get_output_embeddings().weight.shape[0]
    monkeypatch.setattr(adapter, "LM_HEAD_TILE_ELEMENTS", 300 * vocab)
    MultiTurnGRPOTrainer(model, config(tmp_path), env_factory=toy_env, train_dataset=envs.toy_tasks(4),
                         processing_class=tok)
    assert chunked_logprob.TOKEN_CHUNK_SIZE == 300


def test_paper_loss_defaults(tmp_path):
    args = MultiTurnGRPOConfig(output_dir=str(tmp_path), report_to=[], use_cpu=True)
    assert (args.loss_type, args.importance_sampling_level, args.use_bias_correction_kl, args.scale_rewards) == (
        "dapo", "token", False, "group")
    assert args.router_aux_loss_coef == 0.0 and args.max_completion_length == args.max_new_tokens_per_turn


def test_toy_run_logs_metrics_eval_and_episodes(tiny_checkpoint, tmp_path):
    model, tok = load(tiny_checkpoint)
    logs = Logs()
    args = config(tmp_path, eval_strategy="steps", eval_steps=2, per_device_eval_batch_size=2, log_episodes_steps=1)
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=toy_env, train_dataset=envs.toy_tasks(8),
                                   eval_dataset=envs.toy_tasks(2), processing_class=tok, callbacks=[logs])
    trainer.train()
    train = [entry for entry in logs.logs if "loss" in entry]
    assert len(train) == 2
    for name in ("episode/reward_mean", "episode/reward_std", "episode/success_rate", "episode/turns_mean",
                 "episode/tool_calls_mean", "episode/invalid_actions_mean", "tokens/agent_mean", "tokens/context_mean",
                 "traces/train_score_proxy", "traces/trajectory_reward_proxy", "time/rollout_s", "time/update_s",
                 "rewards/env_reward/mean"):
        assert all(name in entry for entry in train), name
    evals = [entry for entry in logs.logs if "eval_traces/val_reward_mean@1" in entry]
    assert len(evals) == 1 and 0.0 <= evals[0]["eval_traces/val_reward_mean@1"] <= 1.0
    # The agent-token metric is the loss-mask count: 2 turns x 6 sampled tokens unless EOS came earlier.
    assert 0 < train[-1]["tokens/agent_mean"] <= 2 * 6
    records = [json.loads(line) for line in (tmp_path / EPISODES_FILE).read_text().splitlines()]
    assert {r["mode"] for r in records} == {"train", "eval"}
    assert sum(r["mode"] == "train" for r in records) == 2 * 4  # both steps, all episodes
    # Each group of G=2 consecutive rollouts shares one task (the row passed to reset).
    tasks = [r["row"]["task_id"] for r in records if r["mode"] == "train" and r["step"] == 0]
    assert tasks[0::2] == tasks[1::2] and len(set(tasks)) == 2
    for r in records:
        assert r["messages"][0]["role"] == "system" and r["termination_reason"] == "complete"
        assert r["reward"] == pytest.approx(r["reward_info"]["reward"]) and r["row"]["task_id"].startswith("toy-")
        assert any(m["role"] == "assistant" for m in r["messages"])


def test_peft_lora_with_reference(tiny_checkpoint, tmp_path):
    model, tok = load(tiny_checkpoint, "qwen3")
    peft_config = LoraConfig(r=4, lora_alpha=8, target_modules=["q_proj", "v_proj"], lora_dropout=0.0)
    args = config(tmp_path, beta=0.1, learning_rate=5e-2, max_steps=2)
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=toy_env, train_dataset=envs.toy_tasks(8),
                                   processing_class=tok, peft_config=peft_config)
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    trainer.train()
    after = dict(trainer.model.named_parameters())
    changed = {n for n in before if not torch.equal(before[n], after[n].detach())}
    assert changed and all("lora_" in n for n in changed)
    assert all(entry.get("kl") is not None for entry in trainer.state.log_history if "loss" in entry)


def test_trains_with_sink_flex_attention(tiny_checkpoint, tmp_path):
    from transformers import AttentionInterface

    import modeling_sinkmoe

    assert AttentionInterface._global_mapping["sink_flex"] is modeling_sinkmoe.sink_flex.sink_flex_attention_forward
    model, tok = load(tiny_checkpoint, attn="sink_flex")
    args = config(tmp_path, learning_rate=5e-2)
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=toy_env, train_dataset=envs.toy_tasks(8),
                                   processing_class=tok)
    before = {n: p.detach().clone() for n, p in trainer.model.named_parameters()}
    trainer.train()
    assert trainer.model.config._attn_implementation == "sink_flex"
    assert any(not torch.equal(before[n], p.detach()) for n, p in trainer.model.named_parameters())
    assert all(torch.isfinite(torch.tensor(e["loss"])) for e in trainer.state.log_history if "loss" in e)


class CountingEnv(gym.Env):
    """Never terminates on its own; the trainer's turn budget must end it."""

    def reset(self, *, seed=None, options=None):
        return [{"role": "user", "content": "hi"}], {}

    def step(self, action):
        return [{"role": "user", "content": "more"}], 0.0, False, False, {}


def test_env_that_never_terminates_is_cut_by_the_turn_budget(tiny_checkpoint, tmp_path):
    model, tok = load(tiny_checkpoint)
    args = config(tmp_path, max_turns=3, max_steps=1, mask_truncated_episodes=True)
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=CountingEnv,
                                   train_dataset=Dataset.from_dict({"task_id": ["a", "b"]}), processing_class=tok)
    batches = []
    original = trainer.compute_loss
    trainer.compute_loss = lambda model, inputs, *a, **kw: batches.append(inputs) or original(model, inputs, *a, **kw)
    trainer.train()
    assert {(e.reason, e.turns, e.reward) for e in trainer.last_episodes} == {("max_turns", 3, 0.0)}
    assert trainer.state.log_history[0]["episode/termination/max_turns"] == 1.0
    assert trainer.state.log_history[0]["episode/truncated_ratio"] == 1.0
    # mask_truncated_episodes: budget-cut episodes carry no loss tokens.
    assert all(e.agent_tokens > 0 for e in trainer.last_episodes)
    assert batches and all(int((b["completion_mask"] * b["tool_mask"]).sum()) == 0 for b in batches)


@pytest.mark.slow
def test_retail_env_with_scripted_user(tiny_checkpoint, tmp_path):
    """Plumbing on tau2 retail (a 7K-token policy prompt): masks, lengths, rewards and the episode log.

    Slow (minutes on 2 shared cores: 7K-token prefill per turn and backward); test_trainer_rollout.py runs the same
    env under a scripted policy in the default run."""
    model, tok = load(tiny_checkpoint)
    tasks = envs.load_tasks("retail", "train").select(range(1))
    args = config(tmp_path, env_id="SinkFlex/Tau2Retail-v0", env_kwargs={"user": "scripted"},
                  per_device_train_batch_size=2, max_steps=1, max_turns=2, max_new_tokens_per_turn=8,
                  max_episode_tokens=9000, log_episodes_steps=1)
    trainer = MultiTurnGRPOTrainer(model, args, train_dataset=tasks, processing_class=tok)
    trainer.train()
    episodes = trainer.last_episodes
    assert len(episodes) == 2
    for e in episodes:
        assert len(e) <= 9000 and len(e.prompt_ids) > 5000 and e.turns == 2 and e.reason == "max_turns"
        assert 0 < e.agent_tokens <= 2 * 8 and len(e.env_mask) == len(e.completion_ids)
        assert e.reward == 0.0 and e.info["turns"] == 2
        roles = [m["role"] for m in e.messages]
        assert roles[:3] == ["system", "user", "assistant"] and roles.count("assistant") == 2
        # The simulated user (or a tool) answered the first turn, and its tokens are context.
        between = e.completion_ids[e.env_mask.index(0):len(e.env_mask) - e.env_mask[::-1].index(0)]
        assert tok.decode(between).count("<|im_start|>") >= 2
    records = [json.loads(line) for line in (tmp_path / EPISODES_FILE).read_text().splitlines()]
    assert len(records) == 2 and all(r["row"]["task_id"] == tasks[0]["task_id"] for r in records)


class CoinEnv(gym.Env):
    """One turn a task: task "coin" scores 0 or 1 at random (from the env's seeded RNG), task "flat" always 0."""

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.task = (options or {})["task_id"]
        return [{"role": "system", "content": "Answer."}, {"role": "user", "content": "Say hi."}], {}

    def step(self, action):
        reward = float(self.np_random.integers(2)) if self.task == "coin" else 0.0
        return [], reward, True, False, {}


def test_dynamic_sampling_trains_on_groups_with_signal(tiny_checkpoint, tmp_path):
    model, tok = load(tiny_checkpoint)
    logs = Logs()
    args = config(tmp_path, dynamic_sampling=True, max_resample_rounds=2, log_episodes_steps=1, max_steps=3)
    tasks = Dataset.from_list([{"task_id": "flat"}, {"task_id": "coin"}])
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=CoinEnv, train_dataset=tasks, processing_class=tok,
                                   callbacks=[logs])
    trainer.train()
    train = [entry for entry in logs.logs if "loss" in entry]
    # Every batch holds one group of each task (2 tasks x 2 rollouts), so the "flat" group is always flat.
    assert all(entry["sampling/flat_groups_first"] >= 0.5 for entry in train)
    assert all(entry["sampling/resampled_episodes"] >= 2 for entry in train)
    records = [json.loads(line) for line in (tmp_path / EPISODES_FILE).read_text().splitlines()]
    # The episodes written (and trained on) are the refilled batch: more coin rollouts than the sampler's one group.
    coin = sum(r["row"]["task_id"] == "coin" for r in records)
    assert len(records) == 3 * 4 and coin > 3 * 2
    left = [entry["sampling/flat_groups_left"] for entry in train]
    assert all(0.0 <= f <= 1.0 for f in left) and min(left) < 0.5


def test_oversampled_groups_are_rolled_out_in_the_batch_pass(tiny_checkpoint, tmp_path):
    """With `oversample_groups`, each round's first pass holds the batch and the extra groups; an extra coin group
    with signal takes the flat group's place without a refill round, and the episodes written are the batch's."""
    model, tok = load(tiny_checkpoint)
    logs = Logs()
    args = config(tmp_path, dynamic_sampling=True, max_resample_rounds=2, oversample_groups=2, log_episodes_steps=1,
                  max_steps=3)
    tasks = Dataset.from_list([{"task_id": "flat"}, {"task_id": "coin"}])
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=CoinEnv, train_dataset=tasks, processing_class=tok,
                                   callbacks=[logs])
    sizes, run = [], trainer.rollout_worker.run
    trainer.rollout_worker.run = lambda rows: sizes.append(len(rows)) or run(rows)
    trainer.train()
    train = [entry for entry in logs.logs if "loss" in entry]
    assert sizes.count(8) == 3 and all(size in (8, 2, 4) for size in sizes)  # batch + 2 extras; refills: 1-2 groups
    records = [json.loads(line) for line in (tmp_path / EPISODES_FILE).read_text().splitlines()]
    assert len(records) == 3 * 4  # the batch's episodes only, extras that were not used are not written
    for entry in train:  # a refill round runs exactly when the extras with signal were fewer than the flat groups
        flat, used = round(entry["sampling/flat_groups_first"] * 2), entry["sampling/extra_groups_used"]
        assert 0 <= used <= flat and (entry["sampling/resampled_episodes"] > 0) == (used < flat)
    with pytest.raises(ValueError, match="needs dynamic_sampling"):
        config(tmp_path, oversample_groups=1)


def test_dynamic_sampling_needs_a_map_style_dataset(tiny_checkpoint, tmp_path):
    model, tok = load(tiny_checkpoint)
    stream = Dataset.from_list([{"task_id": "coin"}]).to_iterable_dataset()
    with pytest.raises(ValueError, match="map-style"):
        MultiTurnGRPOTrainer(model, config(tmp_path, dynamic_sampling=True), env_factory=CoinEnv,
                             train_dataset=stream, processing_class=tok)
