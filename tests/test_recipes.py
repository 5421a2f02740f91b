"""The recipes as a user runs them: configs that parse and fit the real architectures, fail-fast errors, a tiny
end-to-end training run (mock domain: short prompts), resume, Ctrl-C, swapped checkpoints, evaluation."""

import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import types
from pathlib import Path

import gymnasium
import pytest
import torch
from transformers import AutoModelForCausalLM, TrainerCallback

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import eval_retail  # noqa: E402
import grpo_retail  # noqa: E402
import recipe_utils as ru  # noqa: E402

CONFIGS = sorted(p for p in (ROOT / "recipes" / "configs").glob("*.yaml") if not p.stem.startswith("sft_"))  # GRPO
ACCELERATE = sorted((ROOT / "recipes" / "accelerate").glob("*.yaml"))

def _fast_config() -> str:
    """The default config without its retail task lists (the fast runs use the mock domain's tasks)."""
    lines = (ROOT / "recipes/configs/tiny_cpu.yaml").read_text().splitlines()
    kept = [line for line in lines if not line.startswith(("task_ids:", "eval_task_ids:", "eval_on_start:"))]
    path = Path(tempfile.mkdtemp(prefix="fast-config-")) / "fast.yaml"
    path.write_text("\n".join(kept) + "\n")
    return str(path)


# One cheap training step on tau2's mock domain (1.3K-token prompts instead of retail's 7K).
FAST = ["--config", _fast_config(), "--num_generations_eval", "1", "--domain", "mock", "--train_split", "base", "--eval_split", "base", "--num_eval_tasks", "1",
        "--env_id", "SinkFlex/Tau2Mock-v0", "--num_generations", "2", "--per_device_train_batch_size", "2",
        "--per_device_eval_batch_size", "1", "--max_new_tokens_per_turn", "8", "--max_turns", "2",
        "--max_steps", "1", "--num_iterations", "1", "--eval_steps", "1", "--save_steps", "1", "--disable_tqdm", "true",
        "--dynamic_sampling", "false"]  # mock groups are mostly flat: refills would triple the rollouts (tested apart)


def run(argv, callbacks=()):
    return grpo_retail.main(argv, callbacks=callbacks)


def fails_with(capsys, main, *args) -> str:
    with pytest.raises(SystemExit) as exit_info:
        ru.run_main(lambda: main(*args))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_parses_and_its_env_builds(path, tmp_path):
    # --use_cpu: the GPU configs ask for bf16, which TrainingArguments refuses without a device that has it.
    script, args, model_args = grpo_retail.parse_args(["--config", str(path), "--output_dir", str(tmp_path),
                                                       "--use_cpu", "true"])
    assert ru.check_attn_implementation(model_args.attn_implementation) == "sink_flex"
    assert (args.loss_type, args.importance_sampling_level, args.use_bias_correction_kl) == ("dapo", "token", False)
    assert args.max_completion_length == args.max_new_tokens_per_turn
    import envs  # noqa: F401
    from envs.users import resolve_endpoint

    env = gymnasium.make(args.env_id, **args.env_kwargs)  # user-simulator settings are valid (no call is made)
    kwargs = args.env_kwargs
    if kwargs["user"] == "openai":  # the server is asked for the configured (served) name, at the configured URL
        user = env.unwrapped.user
        assert user.endpoint == resolve_endpoint(kwargs["model"], kwargs.get("provider", "openai"), kwargs["api_base"])
        assert user.endpoint.served_model == kwargs["model"]
        assert user.endpoint.url == f"{kwargs['api_base']}/chat/completions"
    env.close()


@pytest.mark.parametrize("path", [p for p in CONFIGS if "tiny" not in p.stem], ids=lambda p: p.stem)
def test_gpu_config_lora_targets_exist_in_the_architecture(path, tmp_path, tiny_checkpoint):
    from peft import get_peft_model
    from trl import get_peft_config

    _, _, model_args = grpo_retail.parse_args(["--config", str(path), "--output_dir", str(tmp_path), "--use_cpu",
                                               "true"])
    arch = "gpt_oss" if "gpt_oss" in path.stem else "qwen3"
    model = AutoModelForCausalLM.from_pretrained(tiny_checkpoint(arch))
    peft_model = get_peft_model(model, get_peft_config(model_args))
    names = [n for n, p in peft_model.named_parameters() if p.requires_grad]
    for target in model_args.lora_target_modules:
        assert sum(f".{target}.lora_A" in n for n in names) == model.config.num_hidden_layers, target
    # PEFT names a wrapped parameter after its module: one lora_A per targeted parameter under `mlp.experts`.
    targets = model_args.lora_target_parameters or []
    modules = {t.rsplit(".", 1)[0] for t in targets}
    found = sum(any(f".{m}." in n for m in modules) and "lora_A" in n for n in names)
    assert found == len(targets) * model.config.num_hidden_layers


# What each accelerate config means, and the words of its header comment that promise it.
ACCELERATE_MEANING = {
    "cpu": ({"distributed_type": "NO", "num_processes": 1, "use_cpu": True, "mixed_precision": "no"},
            "One CPU process"),
    "ddp": ({"distributed_type": "MULTI_GPU", "num_processes": 8, "use_cpu": False, "mixed_precision": "bf16"},
            "Data parallel on one node"),
    "fsdp2": ({"distributed_type": "FSDP", "num_processes": 8, "use_cpu": False, "mixed_precision": "bf16",
               "fsdp_version": 2, "fsdp_state_dict_type": "FULL_STATE_DICT"}, "Full state dict on save"),
    "zero3": ({"distributed_type": "DEEPSPEED", "num_processes": 8, "use_cpu": False, "mixed_precision": "bf16",
               "zero_stage": 3, "zero3_save_16bit_model": True}, "16-bit weights gathered on save"),
}


@pytest.mark.parametrize("path", ACCELERATE, ids=lambda p: p.stem)
def test_accelerate_configs_mean_what_their_headers_and_the_gpu_configs_say(path):
    import dry_run
    from accelerate.commands.config.config_args import load_config_from_file

    want, promise = ACCELERATE_MEANING[path.stem]
    config = load_config_from_file(str(path))
    got = {"distributed_type": config.distributed_type.value, "num_processes": config.num_processes,
           "use_cpu": config.use_cpu, "mixed_precision": config.mixed_precision,
           **(config.fsdp_config or {}), **(config.deepspeed_config or {})}
    assert {k: got.get(k) for k in want} == want
    header = path.read_text().split("\ncompute_environment:")[0]
    assert promise in header
    if not config.use_cpu:
        assert f"{config.num_processes} processes = {config.num_processes} GPUs" in " ".join(header.split())
    plan = dry_run.Plan()  # the dry run reads the same world size from it
    assert dry_run.accelerate_settings(plan, str(path))[:2] == (config.num_processes, config.use_cpu)
    for gpu_config in [p for p in CONFIGS if "tiny" not in p.stem]:  # "GPUs: 8 training processes (... fsdp2.yaml"
        text = " ".join(line.lstrip("# ") for line in gpu_config.read_text().splitlines() if line.startswith("#"))
        named = re.search(r"GPUs: (\d+) training processes \(num_processes of ([^)]*)\)", text)
        if path.name in named.group(2):
            assert int(named.group(1)) == config.num_processes, gpu_config.name


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--attn_implementation", "no_such_attention"], "unknown attn_implementation 'no_such_attention'"),
        (["--model_name_or_path", "/nonexistent/checkpoint"], "cannot load model '/nonexistent/checkpoint'"),
        (["--model_name_or_path", "no-such-org/no-such-model"], "cannot load model 'no-such-org/no-such-model'"),
        (["--env_kwargs", '{"user": "openai", "model": "m", "api_base": "http://127.0.0.1:9/v1"}'],
         "environment failed to start"),
        (["--domain", "no_such_domain"], "cannot load tasks"),
        (["--task_ids", "no_such_task"], "unknown mock task ids: no_such_task"),
        (["--eval_task_ids", "no_such_task"], "unknown mock task ids: no_such_task"),
    ],
)
def test_bad_input_is_one_error_line_before_training(extra, message, tmp_path, capsys):
    out = tmp_path / "run"
    err = fails_with(capsys, run, [*FAST, "--output_dir", str(out), *extra])
    assert message in err
    assert not out.exists()  # nothing half-written


def test_wrong_type_in_yaml_names_the_field(tmp_path, capsys):
    config = tmp_path / "bad.yaml"
    config.write_text((ROOT / "recipes/configs/tiny_cpu.yaml").read_text() + "num_eval_tasks: [1, 2]\n")
    err = fails_with(capsys, run, ["--config", str(config), "--output_dir", str(tmp_path / "run")])
    assert "num_eval_tasks must be int" in err


def test_output_dir_holding_another_run_is_refused(tmp_path, capsys):
    (tmp_path / "metrics.jsonl").write_text("{}\n")
    err = fails_with(capsys, run, [*FAST, "--output_dir", str(tmp_path)])
    assert "already holds a run" in err


def test_unknown_attention_exits_nonzero_from_the_command_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "recipes/grpo_retail.py"), "--attn_implementation", "nope", "--output_dir",
         str(tmp_path / "run")], capture_output=True, text=True, timeout=300, env={**os.environ, "CI": "1"})
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines()[-1].startswith("error: unknown attn_implementation 'nope'")


def test_train_then_resume_keeps_steps_and_history(tiny_checkpoint, tmp_path):
    out = tmp_path / "run"
    first = run([*FAST, "--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(out)])
    assert first["steps"] == 1 and not first["interrupted"]
    for name in ("metrics.jsonl", "episodes.jsonl", "learning_curve.png", "summary.json", "model.safetensors"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    episodes = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert {e["mode"] for e in episodes} == {"train", "eval"} and all("reward" in e for e in episodes)
    model = AutoModelForCausalLM.from_pretrained(out, attn_implementation="sink_flex")
    assert model.config._attn_implementation == "sink_flex"
    assert [p.name for p in ru.complete_checkpoints(out)] == ["checkpoint-1"]

    (out / "checkpoint-7").mkdir()  # a save killed halfway: no completion marker
    second = run([*FAST, "--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(out), "--max_steps",
                  "2", "--resume_from_checkpoint", "true"])
    assert second["steps"] == 2 and not (out / "checkpoint-7").exists()
    history = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in history if "episode/reward_mean" in r] == [1, 2]
    assert [s for s, _ in second["val_reward_mean@1"]] == [1, 2]


def test_ctrl_c_stops_after_the_step_with_a_complete_checkpoint(tiny_checkpoint, tmp_path):
    class PressCtrlC(TrainerCallback):
        def on_step_begin(self, args, state, control, **kwargs):
            os.kill(os.getpid(), signal.SIGINT)

    out = tmp_path / "run"
    before = signal.getsignal(signal.SIGINT)
    summary = run([*FAST, "--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(out), "--max_steps",
                   "3", "--save_steps", "10", "--eval_steps", "10"], callbacks=(PressCtrlC(),))
    assert summary["interrupted"] and summary["steps"] == 1
    assert [p.name for p in ru.complete_checkpoints(out)] == ["checkpoint-1"]
    assert not (out / "model.safetensors").exists()  # no final model from an interrupted run
    assert signal.getsignal(signal.SIGINT) is before


@pytest.mark.parametrize("arch", ["gpt_oss", "qwen3"])
def test_swapped_checkpoint_with_lora_trains(arch, tiny_checkpoint, tmp_path):
    out = tmp_path / "run"
    summary = run([*FAST, "--model_name_or_path", str(tiny_checkpoint(arch)), "--output_dir", str(out),
                   "--use_peft", "true", "--lora_r", "4", "--lora_target_modules", "q_proj", "v_proj"])
    assert summary["steps"] == 1
    assert (out / "adapter_config.json").exists()


@pytest.mark.parametrize("config", ["tiny_cpu.yaml", "confirm_tiny_cpu.yaml"])
def test_default_config_budgets_fit_the_expert_episodes_of_its_tasks(config, tiny_checkpoint):
    """The default job's (and its confirmation's) turn and token budgets leave room for a perfect agent on every
    task it trains on."""

    from envs import OracleAgent
    from envs.tasks import get_task, split_ids
    from trainer.expert import record_expert_episodes
    from trainer.rendering import ChatRenderer

    script, args, _ = grpo_retail.parse_args(["--config", str(ROOT / "recipes/configs" / config), "--output_dir",
                                              "unused"])
    assert script.task_ids and set(script.eval_task_ids) == set(script.task_ids)
    assert set(script.task_ids) <= set(split_ids("retail", "train"))  # never trains on held-out tasks
    tokenizer, eos = ru.load_tokenizer(str(tiny_checkpoint()))
    solved, unsolved = record_expert_episodes(
        args.rollout_budget.env_factory(args.env_id, args.env_kwargs), ChatRenderer(tokenizer, eos),
        [{"task_id": t} for t in script.task_ids], lambda row: OracleAgent(get_task("retail", row["task_id"])),
        args.rollout_budget)
    assert not unsolved and len(solved) == len(script.task_ids)
    assert max(len(e) for e in solved) < args.max_episode_tokens
    # At least half the tasks need two or more tool calls including a write (tool use, not talk alone).
    writes = [sum(1 for m in e.messages for c in m.get("tool_calls") or [] if c["function"]["name"].startswith(
        ("cancel", "modify", "exchange", "return"))) for e in solved]
    assert sum(w >= 2 for w in writes) * 2 >= len(writes) and all(w >= 1 for w in writes)


@pytest.mark.slow
def test_default_retail_recipe_runs(tmp_path):
    summary = run(["--output_dir", str(tmp_path / "run"), "--max_steps", "2", "--eval_steps", "2"])
    assert summary["steps"] == 2 and len(summary["val_reward_mean@1"]) == 2  # before the first step and after the last


def test_pass_hat_k_matches_a_hand_computation():
    def episode(task, reward):
        return {"mode": "eval", "row": {"task_id": task}, "reward": reward}

    episodes = [episode("a", 1.0), episode("a", 1.0), episode("a", 0.0), episode("b", 0.0), episode("b", 0.0),
                episode("b", 1.0), {"mode": "train", "row": {"task_id": "a"}, "reward": 0.0}]
    args = eval_retail.EvalArguments(num_trials=3)
    res = eval_retail.results(args, "m", "sink_flex", episodes, {})
    # a: 2 of 3 succeed -> pass^1 2/3, pass^2 C(2,2)/C(3,2) = 1/3, pass^3 0; b: 1 of 3 -> 1/3, 0, 0.
    assert res["pass^1"] == pytest.approx((2 / 3 + 1 / 3) / 2)
    assert res["pass^2"] == pytest.approx((1 / 3 + 0) / 2)
    assert res["pass^3"] == 0.0 and res["tasks"] == 2 and res["faulted_episodes"] == 0
    assert res["reward_se@1"] == pytest.approx((0.5 * 0.5 * 6 / 5 / 6) ** 0.5)  # 3 of the 6 episodes passed


def test_infrastructure_faults_are_counted_not_scored(capsys):
    """An episode the env could not run (timeout, env error) says nothing about the agent: it is counted beside
    pass^k, not averaged in as a zero; when no episode ran to an end there is no score to print."""
    def episode(task, reward, reason="complete", error=None):
        return {"mode": "eval", "row": {"task_id": task}, "reward": reward, "termination_reason": reason,
                "error": error}

    timeout = {"reason": "env_timeout", "error": "reset: None"}
    episodes = [episode("a", 1.0), episode("a", 0.0, **timeout), episode("b", 0.0), episode("b", 1.0),
                episode("c", 0.0, **timeout), episode("c", 0.0, "env_error", "UserSimulatorError: 500")]
    res = eval_retail.results(eval_retail.EvalArguments(num_trials=2), "m", "sink_flex", episodes, {})
    assert res["tasks"] == 2 and res["faulted_episodes"] == 3 and res["faults"] == {"env_timeout": 2, "env_error": 1}
    assert res["pass^1"] == pytest.approx((1.0 + 0.5) / 2)  # a: 1 of its 1 finished trial; b: 1 of 2; c: none
    assert res["pass^2"] == pytest.approx(0.0)  # only b has two finished trials
    rows = {r["task_id"]: r for r in res["per_task"]}
    assert (rows["a"]["trials"], rows["a"]["faulted"], rows["a"]["pass^2"]) == (1, 1, None)
    assert (rows["c"]["trials"], rows["c"]["reward_mean"]) == (0, None)
    eval_retail.print_table(res)
    out = capsys.readouterr().out
    assert "3 episodes ended by an infrastructure fault (env_timeout: 2, env_error: 1)" in out
    assert "retail/test, 2 tasks x 2 trials" in out
    named = eval_retail.results(eval_retail.EvalArguments(num_trials=2, task_ids=["a", "b"]), "m", "sink_flex",
                                episodes, {})
    eval_retail.print_table(named)  # tasks named by id come from no split, whatever --split says
    assert named["split"] is None and "retail tasks a b, 2 tasks x 2 trials" in capsys.readouterr().out
    with pytest.raises(ru.RecipeError, match=r"no episode ran to an end: 2 ended .* \(first: env_timeout: reset"):
        eval_retail.results(eval_retail.EvalArguments(num_trials=1), "m", "sink_flex", episodes[4:5] * 2, {})


def test_eval_recipe_end_to_end(tiny_checkpoint, tmp_path):
    out = tmp_path / "eval"
    res = eval_retail.main(["--model_name_or_path", str(tiny_checkpoint()), "--domain", "mock", "--split", "base",
                            "--env_id", "SinkFlex/Tau2Mock-v0", "--num_tasks", "2", "--num_trials", "2",
                            "--max_turns", "2", "--max_new_tokens_per_turn", "8", "--use_cpu", "true",
                            "--output_dir", str(out)])
    assert res["tasks"] == 2 and all(row["trials"] == 2 for row in res["per_task"])
    assert res["reward_mean@1"] == pytest.approx(res["trainer_logged_val_reward_mean@1"])
    assert json.loads((out / "results.json").read_text())["pass^2"] == res["pass^2"]
    assert (out / "tasks.csv").read_text().splitlines()[0].startswith("task_id,trials,faulted,successes")


def test_greedy_evaluation_does_not_sample(tiny_checkpoint, tmp_path, capsys, monkeypatch):
    """`--greedy`: two seeds generate the same tokens; sampled at temperature 1 they differ."""
    from transformers import GenerationMixin

    generated, real = [], GenerationMixin.generate

    def spy(self, *args, **kwargs):
        out = real(self, *args, **kwargs)
        generated[-1].append((out if isinstance(out, torch.Tensor) else out.sequences).tolist())
        return out

    monkeypatch.setattr(GenerationMixin, "generate", spy)

    def run(seed, *extra):
        generated.append([])
        return eval_retail.main(["--model_name_or_path", str(tiny_checkpoint()), "--domain", "mock", "--split", "base",
                                 "--env_id", "SinkFlex/Tau2Mock-v0", "--num_tasks", "2", "--max_turns", "2",
                                 "--max_new_tokens_per_turn", "12", "--use_cpu", "true", "--seed", str(seed), *extra,
                                 "--output_dir", str(tmp_path / f"{seed}{''.join(extra)}")])

    greedy = [run(seed, "--greedy", "true") for seed in (0, 1)]
    assert generated[0] and generated[0] == generated[1] and greedy[0]["decoding"] == "greedy"
    assert "2 tasks x 1 trials, greedy:" in capsys.readouterr().out
    sampled = [run(seed) for seed in (0, 1)]
    assert generated[2] and generated[2] != generated[3]
    assert sampled[0]["decoding"] == "sampled at temperature 1.0"


def test_domain_switches_a_sinkflex_env_id_to_that_domains():
    assert ru.env_id_for("telecom", "SinkFlex/Tau2Retail-v0") == "SinkFlex/Tau2Telecom-v0"
    assert ru.env_id_for("retail", "SinkFlex/Tau2Retail-v0") == "SinkFlex/Tau2Retail-v0"
    assert ru.env_id_for("telecom", "SinkFlex/ToyTool-v0") == "SinkFlex/ToyTool-v0"  # not a tau2 id: kept
    assert ru.env_id_for("telecom", "my/OwnEnv-v0") == "my/OwnEnv-v0"
    with pytest.raises(ru.RecipeError, match="no SinkFlex env id serves 'nowhere'"):
        ru.env_id_for("nowhere", "SinkFlex/Tau2Retail-v0")


TELECOM_TASK = "[service_issue]airplane_mode_on|unseat_sim_card[PERSONA:None]"


def test_telecom_trains_and_evaluates_with_domain_alone(tiny_checkpoint, tmp_path):
    # A retail config plus `--domain telecom`: the env id follows the domain, the user acts on its phone.
    summary = run([*FAST, "--domain", "telecom", "--env_id", "SinkFlex/Tau2Retail-v0", "--task_ids", TELECOM_TASK,
                   "--eval_split", "test", "--max_episode_tokens", "16384", "--model_name_or_path",
                   str(tiny_checkpoint()), "--output_dir", str(tmp_path / "run")])
    assert summary["steps"] == 1 and len(summary["val_reward_mean@1"]) == 1
    episodes = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert {e["row"]["domain"] for e in episodes} == {"telecom"}
    assert all(e["prompt_tokens"] > 14000 for e in episodes)  # the telecom policy, not retail's (7K tokens)
    res = eval_retail.main(["--model_name_or_path", str(tiny_checkpoint()), "--domain", "telecom", "--split", "test",
                            "--num_tasks", "1", "--num_trials", "1", "--max_turns", "2", "--max_new_tokens_per_turn",
                            "8", "--max_episode_tokens", "16384", "--use_cpu", "true", "--output_dir",
                            str(tmp_path / "eval")])
    assert res["tasks"] == 1 and res["domain"] == "telecom"


def test_telecom_config_budgets_fit_its_expert_episodes(tiny_checkpoint, tmp_path):

    from envs import OracleAgent
    from envs.tasks import get_task, split_ids
    from trainer.expert import record_expert_episodes
    from trainer.rendering import ChatRenderer

    script, args, model_args = grpo_retail.parse_args(["--config", str(ROOT / "recipes/configs/telecom_tiny_cpu.yaml"),
                                                       "--output_dir", str(tmp_path)])
    assert model_args.model_name_or_path == ru.TINY and set(script.task_ids) <= set(split_ids("telecom", "train"))
    tokenizer, eos = ru.load_tokenizer(str(tiny_checkpoint()))
    solved, unsolved = record_expert_episodes(
        args.rollout_budget.env_factory(args.env_id, args.env_kwargs), ChatRenderer(tokenizer, eos),
        [{"task_id": t, "domain": "telecom"} for t in script.task_ids],
        lambda row: OracleAgent(get_task("telecom", row["task_id"]), "telecom"), args.rollout_budget)
    assert not unsolved and max(len(e) for e in solved) < args.max_episode_tokens
    # Every task needs the user to act on its phone (a gold user action), not the agent alone.
    assert all(any(a.requestor == "user" for a in get_task("telecom", t).evaluation_criteria.actions)
               for t in script.task_ids)


def test_synth_config_budgets_fit_the_expert_episodes_of_its_short_tasks(tiny_checkpoint):
    """The synthesized config's budgets leave room for a perfect agent on its training tasks with up to two writes."""

    from envs import OracleAgent, synth
    from envs.catalog import row_task
    from trainer.expert import record_expert_episodes
    from trainer.rendering import ChatRenderer

    script, args, _ = grpo_retail.parse_args(["--config", str(ROOT / "recipes/configs/synth_tiny_cpu.yaml"),
                                              "--output_dir", "unused"])
    assert (script.train_split, script.eval_split) == ("synth-train", "synth-test")
    rows = [dict(r) for r in ru.task_set("retail", script.train_split, None, 24, script.task_seed)]
    short = [r for r in rows if len(synth.gold_writes(row_task("retail", r))) <= 2]
    tokenizer, eos = ru.load_tokenizer(str(tiny_checkpoint()))
    solved, unsolved = record_expert_episodes(
        args.rollout_budget.env_factory(args.env_id, args.env_kwargs), ChatRenderer(tokenizer, eos), short,
        lambda row: OracleAgent(row_task("retail", row)), args.rollout_budget)
    assert len(short) >= 16 and not unsolved and len(solved) == len(short)
    assert max(len(e) for e in solved) < args.max_episode_tokens


def test_synthesized_splits_train_and_evaluate(tiny_checkpoint, tmp_path):
    """GRPO on synth-train with synth-test validation, then eval_retail on synth-test: rows carry their tasks."""
    summary = run([*FAST, "--model_name_or_path", str(tiny_checkpoint()), "--domain", "retail",
                   "--env_id", "SinkFlex/Tau2Retail-v0", "--train_split", "synth-train", "--num_train_tasks", "2",
                   "--eval_split", "synth-test", "--num_eval_tasks", "1", "--max_turns", "1", "--max_episode_tokens",
                   "12288", "--output_dir", str(tmp_path / "run")])
    assert summary["steps"] == 1
    episodes = [json.loads(line) for line in (tmp_path / "run" / "episodes.jsonl").read_text().splitlines()]
    assert {e["row"]["split"] for e in episodes} == {"synth-train", "synth-test"}
    assert all(e["row"]["task_id"].startswith(e["row"]["split"]) and e["error"] is None for e in episodes)
    res = eval_retail.main(["--model_name_or_path", str(tiny_checkpoint()), "--split", "synth-test", "--num_tasks", "2",
                            "--max_turns", "1", "--max_new_tokens_per_turn", "4", "--use_cpu", "true",
                            "--output_dir", str(tmp_path / "eval")])
    want = ru.task_set("retail", "synth-test", None, 2, 0)["task_id"]
    assert res["split"] == "synth-test" and sorted(r["task_id"] for r in res["per_task"]) == sorted(want)


def test_closing_table_gives_each_evaluation_its_standard_error():
    before = [1.0] * 24 + [0.0] * 72  # 0.25 over 96 episodes
    after = [1.0] * 48 + [0.0] * 48  # 0.50
    evaluations = [{"step": 0, **grpo_retail.mean_and_se(before)}, {"step": 72, **grpo_retail.mean_and_se(after)}]
    se0, se1 = (0.25 * 0.75 * 96 / 95 / 96) ** 0.5, (0.25 * 96 / 95 / 96) ** 0.5
    assert evaluations[0]["se"] == pytest.approx(se0) and evaluations[1]["episodes"] == 96
    line = grpo_retail.evaluation_change(evaluations)
    ratio = 0.25 / (se0**2 + se1**2) ** 0.5
    assert line == (f"0.250 ± {se0:.3f} (step 0, 96 episodes) -> 0.500 ± {se1:.3f} (step 72, 96 episodes), "
                    f"+0.250 = {ratio:+.1f} SE")
    assert grpo_retail.evaluation_change(evaluations[:1]).startswith("0.250 ± ")
    assert grpo_retail.evaluation_change([]) == "n/a"


def test_cpu_threads_use_every_core_under_accelerate_and_respect_the_users_setting(monkeypatch):
    import torch

    before = torch.get_num_threads()
    cpu = types.SimpleNamespace(use_cpu=True)
    cores = len(os.sched_getaffinity(0))
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        monkeypatch.setenv("ACCELERATE_DYNAMO_BACKEND", "NO")  # what `accelerate launch` sets beside its OMP default
        monkeypatch.setenv("LOCAL_WORLD_SIZE", "1")
        assert ru.use_cpu_threads(None, cpu) == cores == torch.get_num_threads()
        monkeypatch.setenv("LOCAL_WORLD_SIZE", str(2 * cores))
        assert ru.use_cpu_threads(None, cpu) == 1  # never below one thread a process
        assert ru.use_cpu_threads(1, cpu) == 1 == torch.get_num_threads()  # the field wins
        monkeypatch.delenv("ACCELERATE_DYNAMO_BACKEND")
        torch.set_num_threads(before)
        assert ru.use_cpu_threads(None, cpu) is None and torch.get_num_threads() == before  # the user's own OMP
        with pytest.raises(ru.RecipeError, match="cpu_threads must be >= 1"):
            ru.use_cpu_threads(0, cpu)
    finally:
        torch.set_num_threads(before)
