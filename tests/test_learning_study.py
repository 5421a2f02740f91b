"""The learning study's bookkeeping (fast), and the rise itself against its control (slow, ~30 min on 2 cores)."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import learning_study  # noqa: E402


def write_run(out: Path, name: str, reward: float, curve=None, pass1=None):
    run = out / name
    run.mkdir(parents=True)
    (run / "results.json").write_text(json.dumps({"reward_mean@1": reward, "pass^1": reward if pass1 is None else pass1}))
    if curve is not None:
        (run / "metrics.jsonl").write_text("".join(json.dumps({"step": i + 1, "episode/reward_mean": r}) + "\n"
                                                   for i, r in enumerate(curve)) + json.dumps({"step": 9}) + "\n")


def test_study_collects_deltas_per_seed_and_plots(tmp_path):
    for seed, (before, grpo, control) in {0: (0.30, 0.55, 0.32), 1: (0.40, 0.50, 0.36)}.items():
        write_run(tmp_path, f"before-{seed}", before)
        write_run(tmp_path, f"after-grpo-{seed}", grpo)
        write_run(tmp_path, f"after-control-{seed}", control)
        write_run(tmp_path, f"grpo-{seed}", 0.0, curve=[0.1, 0.4])
        write_run(tmp_path, f"control-{seed}", 0.0, curve=[0.2, 0.2])
        write_run(tmp_path, f"heldout-test-grpo-{seed}", 0.0, pass1=0.1 * (seed + 1))
        write_run(tmp_path, f"heldout-test-control-{seed}", 0.0, pass1=0.05)
        write_run(tmp_path, f"heldout-test-greedy-grpo-{seed}", 0.0, pass1=0.2 + 0.1 * seed)
        write_run(tmp_path, f"heldout-test-greedy-control-{seed}", 0.0, pass1=0.1)
    write_run(tmp_path, "heldout-test-before", 0.0, pass1=0.0)
    write_run(tmp_path, "heldout-test-greedy-before", 0.0, pass1=0.025)
    study = learning_study.StudyArguments(seeds=[0, 1], heldout_tasks=3, output_dir=str(tmp_path),
                                          heldout_greedy=True)
    result = learning_study.collect(study, tmp_path, str(Path.home() / "cache" / "warm"), ["a", "b"], 5)
    assert result["start_model"] == str(Path("~") / "cache" / "warm")
    assert result["mean_delta_grpo"] == pytest.approx(((0.55 - 0.30) + (0.50 - 0.40)) / 2)
    assert result["mean_delta_control"] == pytest.approx(((0.32 - 0.30) + (0.36 - 0.40)) / 2)
    assert result["episodes_per_evaluation"] == 10 and result["seeds"][1]["train_curve_grpo"] == [(1, 0.1), (2, 0.4)]
    heldout = result["heldout"]["test"]
    assert heldout["before"]["pass^1"] == 0.0 and heldout["grpo_pass^1_mean"] == pytest.approx(0.15)
    assert heldout["control_pass^1_mean"] == pytest.approx(0.05)
    greedy = result["heldout_greedy"]["test"]
    assert greedy["before"]["pass^1"] == 0.025 and greedy["grpo_pass^1_mean"] == pytest.approx(0.25)
    assert greedy["control_pass^1_mean"] == pytest.approx(0.1)
    # mean rise +0.175 >= 0.15, control -0.01 within 0.05, GRPO above the control in both seeds
    assert result["checks"] == dict.fromkeys(learning_study.checks(study, result), True)
    assert result["seeds"][0]["se"] == {"before": None, "after-grpo": None, "after-control": None}
    study.target_rise = 0.2
    assert list(learning_study.checks(study, result).values()) == [False, True, True]
    # Without control runs the start model's held-out evaluation stands in for every control's.
    study.control_runs = False
    result = learning_study.collect(study, tmp_path, "warm", ["a", "b"], 5)
    assert result["heldout"]["test"]["control_pass^1_mean"] == 0.0
    assert result["heldout_greedy"]["test"]["control_pass^1_mean"] == 0.025
    learning_study.plot(result, tmp_path / "study.png")
    assert (tmp_path / "study.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_held_out_models_are_also_evaluated_greedily_on_request(tmp_path, monkeypatch):
    """`--heldout_greedy true`: each held-out model gets a greedy evaluation (one trial per task) beside its sampled
    one, in its own folder."""
    batches = []
    monkeypatch.setattr(learning_study, "run_jobs", lambda jobs, study: batches.append(jobs))
    monkeypatch.setattr(learning_study, "collect", lambda *a: {})
    for name in ("plot", "print_result"):
        monkeypatch.setattr(learning_study, name, lambda *a: None)
    monkeypatch.setattr(learning_study.ru, "write_atomic", lambda *a: None)
    learning_study.main(["--model_name_or_path", "start", "--seeds", "0", "--heldout_tasks", "2",
                         "--heldout_trials", "4", "--heldout_greedy", "true", "--control_runs", "false",
                         "--output_dir", str(tmp_path)])
    commands = {name: cmd for batch in batches for name, cmd, _ in batch if name.startswith("held-out")}
    assert sorted(commands) == ["held-out test before", "held-out test greedy-before", "held-out test greedy-grpo-0",
                                "held-out test grpo-0"]

    def value(cmd, flag):
        return cmd[cmd.index(flag) + 1]

    greedy, sampled = commands["held-out test greedy-grpo-0"], commands["held-out test grpo-0"]
    assert (value(greedy, "--greedy"), value(greedy, "--num_trials")) == ("True", "1")
    assert (value(sampled, "--greedy"), value(sampled, "--num_trials")) == ("False", "4")
    assert value(greedy, "--output_dir") == str(tmp_path / "heldout-test-greedy-grpo-0")
    assert value(greedy, "--model_name_or_path") == str(tmp_path / "grpo-0")


def test_study_needs_a_fixed_task_set(tmp_path, capsys):
    config = tmp_path / "no-tasks.yaml"
    lines = (ROOT / "recipes/configs/tiny_cpu.yaml").read_text().splitlines()
    config.write_text("\n".join(line for line in lines if not line.startswith("task_ids:")) + "\n")
    with pytest.raises(SystemExit):
        learning_study.ru.run_main(lambda: learning_study.main(["--config", str(config), "--output_dir",
                                                                str(tmp_path / "out")]))
    assert "names no task_ids" in capsys.readouterr().err


@pytest.mark.slow
def test_grpo_ends_above_its_control_over_three_seeds(tmp_path):
    """The learning claim of the project (README, "Result"), at the power three seeds give: averaged over seeds 0-2,
    the default job's sampled reward rises and ends above the same runs at learning rate 0. One seed cannot carry
    it: a 64-episode evaluation has a standard error of ~0.06, so one seed's rise or its gap to the control moves by
    ~0.09 from draw to draw (with 16 rounds of 4 updates, seed 0 rose +0.172 under the batch-1 sampler and +0.031
    under the batched one). The >= +0.15 target is the multi-seed study's, not a test's. ~30 min on 2 cores."""
    result = learning_study.main(["--seeds", "0", "1", "2", "--heldout_tasks", "0", "--output_dir", str(tmp_path)])
    assert result["mean_delta_grpo"] > 0.05, result
    assert result["mean_after_grpo"] > result["mean_after_control"], result


# A stand-in for a GRPO run (the recipe's own Ctrl-C and resume are tested in test_recipes.py): it saves a complete
# checkpoint, then trains until SIGINT, which it answers as the recipe does (summary marked interrupted, exit 0);
# resumed, it finishes. With "--ignore_sigint" it never stops by itself.
STAND_IN = r'''
import json, signal, sys, time
from pathlib import Path
argv = sys.argv[1:]
out = Path(argv[argv.index("--output_dir") + 1])
with (out.parent / "calls.jsonl").open("a") as f:
    f.write(json.dumps(argv) + "\n")
if "--resume_from_checkpoint" in argv:
    (out / "summary.json").write_text(json.dumps({"interrupted": False}))
    sys.exit(0)
(out / "checkpoint-6").mkdir(parents=True)
(out / "checkpoint-6" / "CHECKPOINT_COMPLETE").write_text("")
def stop(*_):
    (out / "summary.json").write_text(json.dumps({"interrupted": True}))
    sys.exit(0)
signal.signal(signal.SIGINT, signal.SIG_IGN if "--ignore_sigint" in argv else stop)
print("training", flush=True)
while True:
    time.sleep(0.05)
'''


def test_a_run_out_of_time_is_stopped_with_a_checkpoint_and_resumed_not_lost(tmp_path):
    script = tmp_path / "grpo_stand_in.py"
    script.write_text(STAND_IN)
    cmd = [sys.executable, str(script), "--output_dir", str(tmp_path / "grpo-0"), "--overwrite_output_dir", "true",
           "--save_steps", "6"]
    study = learning_study.StudyArguments(timeout_s=3, stop_grace_s=10, jobs=1, output_dir=str(tmp_path))
    learning_study.run_jobs([("grpo seed 0", cmd, tmp_path / "grpo-0.log")], study)
    assert json.loads((tmp_path / "grpo-0" / "summary.json").read_text()) == {"interrupted": False}
    first, second = [json.loads(line) for line in (tmp_path / "calls.jsonl").read_text().splitlines()]
    assert first == cmd[2:]
    assert second == [a for a in cmd[2:] if a not in ("--overwrite_output_dir", "true")] + [
        "--resume_from_checkpoint", "true"]  # the same run, from its checkpoint


def test_a_run_that_ignores_the_stop_is_killed_and_fails_the_study(tmp_path):
    script = tmp_path / "grpo_stand_in.py"
    script.write_text(STAND_IN)
    (tmp_path / "grpo-0").mkdir()
    cmd = [sys.executable, str(script), "--output_dir", str(tmp_path / "grpo-0"), "--save_steps", "6",
           "--ignore_sigint"]
    study = learning_study.StudyArguments(timeout_s=2, stop_grace_s=1, resume_attempts=0, jobs=1,
                                          output_dir=str(tmp_path))
    with pytest.raises(learning_study.ru.RecipeError, match=r"grpo seed 0 failed \(timeout\)"):
        learning_study.run_jobs([("grpo seed 0", cmd, tmp_path / "grpo-0.log")], study)
