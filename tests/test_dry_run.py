"""`grpo_retail.py --dry_run true` on the shipped configs, on this machine (no GPU): the plan's key lines (the policy
server command, the user endpoint and the name it is asked for, each as the config's header says), the problems it
must find, and its exit status. Nothing is downloaded or contacted."""

import importlib.util
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import dry_run  # noqa: E402
import grpo_retail  # noqa: E402
import recipe_utils as ru  # noqa: E402

# The GRPO configs (sft_*.yaml are sft_warmstart.py's: another recipe, with other fields).
CONFIGS = sorted(p for p in (ROOT / "recipes" / "configs").glob("*.yaml") if not p.stem.startswith("sft_"))
GPUS = torch.cuda.device_count()


def intended_accelerate_config(path: Path) -> Path:
    """The accelerate config a config's header launches it with; the CPU one for configs that name none."""
    named = re.findall(r"--config_file (recipes/accelerate/\w+\.yaml)", path.read_text())
    return ROOT / (named[0] if named else "recipes/accelerate/cpu.yaml")


def dry(capsys, argv: list[str]) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of the recipe run as its command line runs it."""
    code = 0
    try:
        ru.run_main(lambda: grpo_retail.main([*argv, "--dry_run", "true"]))
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_dry_run_of_each_shipped_config(path, tmp_path, capsys):
    config = yaml.safe_load(path.read_text())
    accelerate = intended_accelerate_config(path)
    code, out, err = dry(capsys, ["--config", str(path), "--accelerate_config", str(accelerate),
                                  "--output_dir", str(tmp_path / "run")])
    assert "dry run: no weights loaded" in out and f"accelerate: {accelerate}" in out
    header = "".join(line for line in path.read_text().splitlines(keepends=True) if line.startswith("#"))
    user = config["env_kwargs"]
    if user["user"] == "openai":  # the endpoint and the name asked for are the YAML's, verbatim
        assert f"POST {user['api_base']}/chat/completions with model {user['model']!r}" in out
        port = user["api_base"].split(":")[-1].split("/")[0]
        assert f"vllm serve {user['model']} --port {port}" in out and f"vllm serve {user['model']} --port {port}" in header
    if config.get("vllm_mode") == "server":  # TRL's client expects this server at vllm_server_host:port
        command = f"trl vllm-serve --model {config['model_name_or_path']} --port {config['vllm_server_port']}"
        assert command in out and command in header
        assert f"connects to http://{config['vllm_server_host']}:{config['vllm_server_port']}" in out
    if config.get("use_cpu"):
        assert accelerate.name == "cpu.yaml" and code == 0 and "problems: none" in out and not err
        return
    assert accelerate.name in ("ddp.yaml", "fsdp2.yaml", "zero3.yaml")
    if GPUS < 8:
        assert code == 2 and err.startswith("error: dry run found") and len(err.strip().splitlines()) == 1
        assert f"8 GPUs needed for the 8 training processes, {GPUS} visible" in out and "8 GPUs needed" in err
    if not dry_run.bf16_device():
        assert "parsed the config with --use_cpu true" in out and "use_cpu: false" in out


def test_gpt_oss_dry_run_from_the_command_line_needs_no_gpu_and_exits_2(tmp_path):
    # No --use_cpu: the bf16 refusal of TrainingArguments on this machine is a note of the dry run, not its end.
    proc = subprocess.run(
        [sys.executable, str(ROOT / "recipes/grpo_retail.py"), "--config", "recipes/configs/gpt_oss_20b.yaml",
         "--dry_run", "true", "--accelerate_config", "recipes/accelerate/fsdp2.yaml", "--output_dir",
         str(tmp_path / "run")], cwd=ROOT, capture_output=True, text=True, timeout=600, env={**os.environ, "CI": "1"})
    assert proc.returncode == (2 if GPUS < 8 else proc.returncode), proc.stderr
    assert "trl vllm-serve --model openai/gpt-oss-20b --port 8000" in proc.stdout
    assert "POST http://localhost:8001/v1/chat/completions with model 'openai/gpt-oss-120b'" in proc.stdout
    if proc.returncode:
        assert proc.stderr.strip().splitlines()[-1].startswith("error: dry run found")
    assert not (tmp_path / "run").exists()


def user_kwargs(**overrides) -> str:
    return json.dumps({"user": "openai", "model": "openai/gpt-oss-120b", "api_base": "http://localhost:8001/v1",
                       **overrides})


def test_user_model_that_litellm_would_misroute_is_caught(tmp_path, capsys):
    # provider null: the name is taken as a litellm route, whose "openai/" litellm strips (the old bug).
    code, out, err = dry(capsys, ["--env_kwargs", user_kwargs(provider=None), "--output_dir", str(tmp_path)])
    problem = "litellm would ask http://localhost:8001/v1 for 'gpt-oss-120b', not 'openai/gpt-oss-120b'"
    assert code == 2 and problem in out and problem in err and "1 problem:" in err
    # The default provider sends the same name verbatim: no problem.
    code, out, err = dry(capsys, ["--env_kwargs", user_kwargs(), "--output_dir", str(tmp_path)])
    assert code == 0 and "with model 'openai/gpt-oss-120b'" in out and "problems: none" in out


def test_user_on_openai_itself_needs_no_server(tmp_path, capsys, monkeypatch):
    for name in ("OPENAI_BASE_URL", "OPENAI_API_BASE"):
        monkeypatch.delenv(name, raising=False)
    code, out, _ = dry(capsys, ["--env_kwargs", user_kwargs(model="gpt-4.1-mini", api_base=None), "--output_dir",
                                str(tmp_path)])
    assert code == 0 and "POST https://api.openai.com/v1/chat/completions with model 'gpt-4.1-mini'" in out
    assert "key from OPENAI_API_KEY" in out and "vllm serve" not in out


def test_user_model_litellm_cannot_route_and_a_bad_env_are_problems(tmp_path, capsys):
    code, out, err = dry(capsys, ["--env_kwargs", user_kwargs(model="Qwen/Qwen3-32B", provider=None),
                                  "--output_dir", str(tmp_path)])
    assert code == 2 and "litellm cannot route user model 'Qwen/Qwen3-32B'" in err
    code, out, err = dry(capsys, ["--env_kwargs", user_kwargs(max_user_tool_calls=-1), "--output_dir", str(tmp_path)])
    assert code == 2 and "env SinkFlex/Tau2Retail-v0 does not build" in err and "max_user_tool_calls must be >= 0" in err
    # the turn limit is the budget's, set once
    code, out, err = dry(capsys, ["--env_kwargs", user_kwargs(max_turns=3), "--output_dir", str(tmp_path)])
    assert code == 2 and "set it once, as the rollout budget's max_turns" in err


def test_policy_model_is_described_without_a_download(tmp_path, capsys, tiny_checkpoint):
    code, out, _ = dry(capsys, ["--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(tmp_path)])
    assert code == 0 and f"model: {tiny_checkpoint()} (local folder: sinkmoe, SinkMoeForCausalLM)" in out
    code, _, err = dry(capsys, ["--model_name_or_path", "/nonexistent/checkpoint", "--output_dir", str(tmp_path)])
    assert code == 2 and "model '/nonexistent/checkpoint' is neither a local folder nor a hub id" in err


def test_world_size_and_missing_extras_come_from_the_accelerate_config(tmp_path, capsys, monkeypatch):
    zero3 = ROOT / "recipes/accelerate/zero3.yaml"
    code, out, err = dry(capsys, ["--accelerate_config", str(zero3), "--use_cpu", "false", "--output_dir",
                                  str(tmp_path / "b")])
    assert code == 2 and "DeepSpeed ZeRO stage 3, 8 processes" in out and "world size: 8" in out
    assert ("deepspeed is not importable" in err) == (importlib.util.find_spec("deepspeed") is None)
    code, _, err = dry(capsys, ["--accelerate_config", str(tmp_path / "none.yaml"), "--output_dir", str(tmp_path)])
    assert code == 2 and "cannot read accelerate config" in err
    # Without one: WORLD_SIZE (a launcher's; set by hand, TrainingArguments would try to join that world), else 1.
    monkeypatch.setenv("WORLD_SIZE", "3")
    assert dry_run.accelerate_settings(dry_run.Plan(), None)[:2] == (3, False)
    monkeypatch.delenv("WORLD_SIZE")
    assert dry_run.accelerate_settings(dry_run.Plan(), None)[:2] == (1, False)


def test_a_real_run_of_a_gpu_config_on_this_machine_still_stops_at_the_bf16_check(tmp_path, capsys):
    if dry_run.bf16_device():
        pytest.skip("this machine has a bf16 device")
    with pytest.raises(SystemExit) as exit_info:
        ru.run_main(lambda: grpo_retail.main(["--config", str(ROOT / "recipes/configs/qwen3.yaml"), "--output_dir",
                                              str(tmp_path / "run")]))
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and err.startswith("error: Your setup doesn't support bf16/gpu")
