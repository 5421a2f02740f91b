"""Does GRPO raise the real tau2 reward? Seeds x {GRPO, the same run with learning_rate 0}, evaluated before and after.

    python benchmarks/learning_study.py --seeds 0 1 2 --jobs 2 --output_dir outputs/learning-study

Every run is the default main job (`grpo_retail.py --config configs/tiny_cpu.yaml`, warm start included) with one
seed; the control is the same run with `learning_rate 0` (same rollouts, no weight change). The metric is the mean
sampled (temperature 1) episode reward on the config's training tasks, `--episodes` episodes (rounded up to whole
trials per task), with the config's budgets: once for the warm start per seed ("before") and once for each run's
final model ("after"), each evaluation with its own sampling seed. Held-out: pass^1..pass^k on the first
`--heldout_tasks` tasks of each `--heldout_splits` split (tau2's test, synth-test), for the start model and for
each GRPO and control run. Runs and evaluations are separate processes (`--jobs` at a time, the cores split between
them). Writes `study.json` and `study.png`.

    python benchmarks/learning_study.py --config recipes/configs/synth_tiny_cpu.yaml --train_tasks 8 \
        --heldout_splits synth-test test --heldout_tasks 40 --model_name_or_path outputs/sft-synth
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # the recipes' shared code
import recipe_utils as ru  # noqa: E402

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


@dataclass
class StudyArguments:
    config: str = field(default=str(RECIPES / "configs" / "tiny_cpu.yaml"), metadata={"help": "GRPO config to study."})
    model_name_or_path: str | None = field(default=None, metadata={"help": "Start checkpoint; default: warm start."})
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2], metadata={"help": "One GRPO + one control per seed."})
    max_steps: int | None = field(default=None, metadata={"help": "GRPO steps per run (default: the config's)."})
    episodes: int = field(default=64, metadata={"help": "Episodes per before/after evaluation (at least)."})
    train_tasks: int | None = field(default=None, metadata={
        "help": "With a config that names no task_ids: evaluate on the first N tasks of its training set."})
    heldout_splits: list[str] = field(default_factory=lambda: ["test"], metadata={
        "help": "Held-out splits for pass^k: tau2's test, synth-test (under the config's task_seed), ..."})
    heldout_tasks: int = field(default=10, metadata={"help": "Tasks of each held-out split (0: skip held-out)."})
    heldout_trials: int = field(default=1, metadata={"help": "Trials per held-out task (pass^1..pass^k)."})
    heldout_greedy: bool = field(default=False, metadata={
        "help": "Also evaluate every held-out model greedily (one trial per task) beside the sampled trials."})
    control_runs: bool = field(default=True, metadata={
        "help": "Train the learning_rate 0 controls. False: the start checkpoint stands in for each control's final "
                "model (a run at learning rate 0 leaves the weights unchanged); only the controls' curves are lost."})
    jobs: int = field(default=2, metadata={"help": "Processes at a time; each gets cores / jobs threads."})
    timeout_s: float = field(default=3600.0, metadata={
        "help": "Time limit of one run or evaluation process. A GRPO run past it is stopped as Ctrl-C stops it "
                "(after its step, with a checkpoint) and resumed from its last checkpoint, `resume_attempts` times."})
    resume_attempts: int = field(default=3, metadata={"help": "Resumes of a GRPO run that ran out of time."})
    stop_grace_s: float = field(default=600.0, metadata={
        "help": "Seconds a run past its time limit gets to finish its step and save before it is killed."})
    output_dir: str = field(default="outputs/learning-study", metadata={"help": "Where runs, evals and results go."})
    target_rise: float = field(default=0.15, metadata={
        "help": "Pre-registered check: the mean rise of GRPO must be at least this."})
    control_band: float = field(default=0.05, metadata={
        "help": "Pre-registered check: the control's mean change must stay within +/- this."})
    reuse_finished: bool = field(default=False, metadata={
        "help": "Skip runs and evaluations whose results are already in output_dir (resume an interrupted study)."})


def heldout_ways(study: StudyArguments) -> list[tuple[str, int, bool]]:
    """How each held-out model is evaluated: `(folder prefix, trials, greedy)`, sampled and, on request, greedy."""
    return [("", study.heldout_trials, False)] + ([("greedy-", 1, True)] if study.heldout_greedy else [])


def eval_command(study: StudyArguments, cfg, model: str, out: Path, seed: int, tasks: list[str] | None,
                 trials: int, split: str = "test", greedy: bool = False) -> list[str]:
    """Evaluate `model` on the named `tasks`, or (held-out) on the first `heldout_tasks` tasks of `split`; sampled
    at temperature 1, or greedily."""
    script, args = cfg
    selection = ["--task_ids", *tasks] if tasks else ["--split", split, "--num_tasks", str(study.heldout_tasks),
                                                      "--task_seed", str(script.task_seed)]
    return [sys.executable, str(RECIPES / "eval_retail.py"), "--model_name_or_path", model, "--domain", script.domain,
            *selection, "--num_trials", str(trials), "--env_id", args.env_id, "--env_kwargs", json.dumps(args.env_kwargs),
            "--max_turns", str(args.max_turns), "--max_new_tokens_per_turn", str(args.max_new_tokens_per_turn),
            "--max_episode_tokens", str(args.max_episode_tokens), "--temperature", "1.0", "--greedy", str(greedy),
            "--seed", str(seed),
            "--tasks_per_batch", str(len(tasks) if tasks else max(1, 16 // trials)), "--use_cpu", "true", "--output_dir", str(out)]


def train_command(study: StudyArguments, model: str, out: Path, seed: int, lr: float | None) -> list[str]:
    """A GRPO run that checkpoints after every round of rollouts (`num_iterations` steps), so that a run stopped
    at its time limit resumes at a round boundary (`resumed`)."""
    import grpo_retail

    _, args, _ = grpo_retail.parse_args(["--config", study.config, "--output_dir", str(out)])
    cmd = [sys.executable, str(RECIPES / "grpo_retail.py"), "--config", study.config, "--model_name_or_path", model,
           "--seed", str(seed), "--output_dir", str(out), "--overwrite_output_dir", "true", "--eval_strategy", "no",
           "--eval_on_start", "false", "--save_strategy", "steps", "--save_steps", str(args.num_iterations),
           "--save_total_limit", "1", "--disable_tqdm", "true"]
    if lr is not None:
        cmd += ["--learning_rate", str(lr)]
    if study.max_steps is not None:
        cmd += ["--max_steps", str(study.max_steps)]
    return cmd


def finished(out: Path) -> bool:
    """An evaluation's results, or a training run's summary that was not interrupted."""
    if (out / "results.json").exists():
        return True
    summary = out / "summary.json"
    return summary.exists() and not json.loads(summary.read_text()).get("interrupted", False)


def resumed(cmd: list[str]) -> list[str]:
    """The same GRPO run, continued from the last complete checkpoint in its output_dir."""
    kept = [a for i, a in enumerate(cmd) if a != "--overwrite_output_dir" and cmd[i - 1] != "--overwrite_output_dir"]
    return kept if "--resume_from_checkpoint" in kept else [*kept, "--resume_from_checkpoint", "true"]


def run_bounded(cmd: list[str], log, env: dict, timeout_s: float, grace_s: float) -> int | str:
    """Run `cmd` to its end, or past `timeout_s` send it SIGINT (the recipes' Ctrl-C: finish the step, save, stop)
    and kill it only if it has not stopped `grace_s` later; the exit status, or "timeout"."""
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    try:
        return proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        return "timeout"


def run_jobs(jobs: list[tuple[str, list[str], Path]], study: StudyArguments) -> None:
    """Run `(name, command, log)` jobs, `study.jobs` at a time. A training job (a GRPO run, which checkpoints: it
    names `--save_steps`) that runs out of time is resumed from its last checkpoint up to `resume_attempts` times; a
    job that fails, or runs out of time for good, stops the study."""
    threads = max(1, (os.cpu_count() or 1) // study.jobs)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}

    def one(job):
        name, cmd, log = job
        out = Path(cmd[cmd.index("--output_dir") + 1])
        training = "--save_steps" in cmd
        if study.reuse_finished and finished(out):
            print(f"  {name}: reused from {out}", flush=True)
            return
        if study.reuse_finished and training and ru.complete_checkpoints(str(out)):
            cmd = resumed(cmd)  # an earlier study stopped inside this run: go on from its checkpoint
        log.parent.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        with log.open("w") as f:
            for _ in range(1 + (study.resume_attempts if training else 0)):
                rc = run_bounded(cmd, f, env, study.timeout_s, study.stop_grace_s)
                if rc != "timeout" or finished(out) or not ru.complete_checkpoints(str(out)):
                    break
                print(f"  {name}: out of time ({study.timeout_s:.0f} s), resuming from its checkpoint", flush=True)
                cmd = resumed(cmd)
        if rc == "timeout" and finished(out):
            rc = 0  # it finished its last step in the grace period
        print(f"  {name}: {'ok' if rc == 0 else f'FAILED ({rc})'} in {time.perf_counter() - start:.0f} s", flush=True)
        if rc != 0:
            raise ru.RecipeError(f"{name} failed ({rc}); see {log}")

    with ThreadPoolExecutor(study.jobs) as pool:
        for future in [pool.submit(one, job) for job in jobs]:
            future.result()


def main(argv: list[str] | None = None) -> dict:
    import grpo_retail
    from transformers import HfArgumentParser

    (study,) = HfArgumentParser(StudyArguments).parse_args_into_dataclasses(argv)
    script, args, model_args = grpo_retail.parse_args(["--config", study.config, "--output_dir", study.output_dir])
    if not script.task_ids and not study.train_tasks:
        raise ru.RecipeError(f"{study.config} names no task_ids: the study evaluates on a fixed set of tasks "
                             "(or pass --train_tasks N for the first N of its training set)")
    tasks = [r["task_id"] for r in ru.task_set(script.domain, script.train_split, script.task_ids,
                                               None if script.task_ids else study.train_tasks, script.task_seed)]
    trials = math.ceil(study.episodes / len(tasks))
    model = str(study.model_name_or_path or model_args.model_name_or_path or grpo_retail.warm_start(script))
    out, cfg = Path(study.output_dir), (script, args)
    print(f"study: {len(study.seeds)} seeds x (GRPO, control lr=0), {len(tasks)} tasks x {trials} trials per "
          f"evaluation, start {model}", flush=True)

    def heldout(name: str, checkpoint: str) -> list:
        return [(f"held-out {split} {way}{name}", eval_command(study, cfg, checkpoint,
                                                               out / f"heldout-{split}-{way}{name}", 0, None, trials,
                                                               split, greedy),
                 out / f"heldout-{split}-{way}{name}.log")
                for split in study.heldout_splits if study.heldout_tasks for way, trials, greedy in heldout_ways(study)]

    jobs = heldout("before", model)
    for s in study.seeds:
        jobs += [(f"before seed {s}", eval_command(study, cfg, model, out / f"before-{s}", 100 + s, tasks, trials),
                  out / f"before-{s}.log"),
                 (f"grpo seed {s}", train_command(study, model, out / f"grpo-{s}", s, None), out / f"grpo-{s}.log")]
        if study.control_runs:
            jobs.append((f"control seed {s}", train_command(study, model, out / f"control-{s}", s, 0.0),
                         out / f"control-{s}.log"))
    run_jobs(jobs, study)
    jobs = []
    for s in study.seeds:
        control = str(out / f"control-{s}") if study.control_runs else model
        jobs += [(f"after grpo seed {s}", eval_command(study, cfg, str(out / f"grpo-{s}"), out / f"after-grpo-{s}",
                                                      200 + s, tasks, trials), out / f"after-grpo-{s}.log"),
                 (f"after control seed {s}", eval_command(study, cfg, control, out / f"after-control-{s}", 300 + s,
                                                         tasks, trials), out / f"after-control-{s}.log"),
                 *heldout(f"grpo-{s}", str(out / f"grpo-{s}"))]
        if study.control_runs:  # else the control's held-out model is the start model, evaluated above
            jobs += heldout(f"control-{s}", control)
    run_jobs(jobs, study)
    result = collect(study, out, model, tasks, trials)
    ru.write_atomic(out / "study.json", json.dumps(result, indent=2))
    plot(result, out / "study.png")
    print_result(result)
    return result


def _reward(path: Path) -> float:
    return json.loads((path / "results.json").read_text())["reward_mean@1"]


def _se(path: Path) -> float | None:
    """The evaluation's standard error over its episodes (None for results written before it was recorded)."""
    return json.loads((path / "results.json").read_text()).get("reward_se@1")


def checks(study: StudyArguments, result: dict) -> dict[str, bool]:
    """The pre-registered criteria: the mean rise, the control's band, and GRPO above its control in every seed."""
    return {f"mean rise of GRPO >= +{study.target_rise:.2f}": result["mean_delta_grpo"] >= study.target_rise,
            f"control's mean change within +/-{study.control_band:.2f}":
                abs(result["mean_delta_control"]) <= study.control_band,
            "GRPO above its control in every seed": all(r["after_grpo"] > r["after_control"] for r in result["seeds"])}


def _curve(run: Path) -> list[tuple[int, float]]:
    if not (run / "metrics.jsonl").exists():  # a control that was not run (control_runs false)
        return []
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    key = "episode/task_reward_mean"  # tau2's reward; runs from before it was logged have the plain reward only
    return [(r["step"], r.get(key, r.get("episode/reward_mean"))) for r in rows if "episode/reward_mean" in r]


def _pass(path: Path) -> dict:
    res = json.loads((path / "results.json").read_text())
    return {k: v for k, v in res.items() if k.startswith("pass^")}


def collect(study: StudyArguments, out: Path, model: str, tasks: list[str], trials: int) -> dict:
    seeds = []
    splits = study.heldout_splits if study.heldout_tasks else []
    for s in study.seeds:
        before = _reward(out / f"before-{s}")
        grpo, control = _reward(out / f"after-grpo-{s}"), _reward(out / f"after-control-{s}")
        seeds.append({"seed": s, "before": before, "after_grpo": grpo, "after_control": control,
                      "se": {k: _se(out / f"{k}-{s}") for k in ("before", "after-grpo", "after-control")},
                      "delta_grpo": grpo - before, "delta_control": control - before,
                      "train_curve_grpo": _curve(out / f"grpo-{s}"), "train_curve_control": _curve(out / f"control-{s}")})
        for split in splits:
            control_eval = f"control-{s}" if study.control_runs else "before"
            for way, _, _ in heldout_ways(study):
                seeds[-1][f"heldout_{split}_{way}grpo"] = _pass(out / f"heldout-{split}-{way}grpo-{s}")
                seeds[-1][f"heldout_{split}_{way}control"] = _pass(out / f"heldout-{split}-{way}{control_eval}")

    def mean(key):
        return sum(r[key] for r in seeds) / len(seeds)

    def pass1_mean(key: str) -> float:
        return sum(r[key]["pass^1"] for r in seeds) / len(seeds)

    def heldout(split: str, way: str = "") -> dict:
        return {"before": _pass(out / f"heldout-{split}-{way}before"),
                "grpo_pass^1_mean": pass1_mean(f"heldout_{split}_{way}grpo"),
                "control_pass^1_mean": pass1_mean(f"heldout_{split}_{way}control")}

    result = {"start_model": ru.shown_path(model), "config": Path(study.config).name, "tasks": tasks,
              "trials_per_task": trials,
              "episodes_per_evaluation": trials * len(tasks), "temperature": 1.0, "control_runs": study.control_runs,
              "seeds": seeds, "mean_delta_grpo": mean("delta_grpo"), "mean_delta_control": mean("delta_control"),
              "mean_before": mean("before"), "mean_after_grpo": mean("after_grpo"),
              "mean_after_control": mean("after_control")}
    result["checks"] = checks(study, result)
    if splits:
        result |= {"heldout_tasks": study.heldout_tasks, "heldout_trials": study.heldout_trials,
                   "heldout": {split: heldout(split) for split in splits}}
        if study.heldout_greedy:
            result["heldout_greedy"] = {split: heldout(split, "greedy-") for split in splits}
    return result


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8), dpi=100)
    for r in result["seeds"]:
        for key, color, label in (("train_curve_grpo", "tab:blue", "GRPO"), ("train_curve_control", "tab:gray",
                                                                              "control (lr 0)")):
            if r[key]:
                left.plot(*zip(*r[key], strict=True), color=color, alpha=0.7, marker="o", ms=2,
                          label=f"{label}" if r is result["seeds"][0] else None)
    left.set(xlabel="step", ylabel="training batch reward (T=1)", ylim=(-0.05, 1.05), title="rollout reward per step")
    left.grid(alpha=0.3)
    left.legend(fontsize=8)
    n = len(result["seeds"])
    for i, r in enumerate(result["seeds"]):
        right.plot([0, 1], [r["before"], r["after_grpo"]], color="tab:blue", marker="o", alpha=0.8,
                   label="GRPO" if i == 0 else None)
        right.plot([0, 1], [r["before"], r["after_control"]], color="tab:gray", marker="s", ls="--", alpha=0.8,
                   label="control (lr 0)" if i == 0 else None)
    right.set_xticks([0, 1], ["before (warm start)", "after"])
    right.set(ylabel=f"mean reward, {result['episodes_per_evaluation']} episodes (T=1)", ylim=(-0.05, 1.05),
              title=f"training tasks, {n} seeds: GRPO {result['mean_delta_grpo']:+.3f}, "
                    f"control {result['mean_delta_control']:+.3f}")
    right.title.set_fontsize(9)
    right.grid(alpha=0.3)
    right.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def print_result(result: dict) -> None:
    print("\n| seed | before | after GRPO | after control | delta GRPO | delta control |\n|---|---|---|---|---|---|")
    for r in result["seeds"]:
        print(f"| {r['seed']} | {r['before']:.3f} | {r['after_grpo']:.3f} | {r['after_control']:.3f} | "
              f"{r['delta_grpo']:+.3f} | {r['delta_control']:+.3f} |")
    print(f"| mean | {result['mean_before']:.3f} | {result['mean_after_grpo']:.3f} | "
          f"{result['mean_after_control']:.3f} | {result['mean_delta_grpo']:+.3f} | {result['mean_delta_control']:+.3f} |")
    ses = [v for r in result["seeds"] for v in r.get("se", {}).values() if v is not None]
    if ses:
        print(f"\nstandard error of one evaluation ({result['episodes_per_evaluation']} episodes): "
              f"{min(ses):.3f}-{max(ses):.3f}")
    for name, passed in result.get("checks", {}).items():
        print(f"{'pass' if passed else 'FAIL'}: {name}")
    for split, h in result.get("heldout", {}).items():
        print(f"\nheld-out {split} ({result['heldout_tasks']} tasks x {result['heldout_trials']} trials): pass^1 "
              f"{h['before']['pass^1']:.3f} before, {h['grpo_pass^1_mean']:.3f} after GRPO, "
              f"{h['control_pass^1_mean']:.3f} after control (means over seeds)")
    for split, h in result.get("heldout_greedy", {}).items():
        print(f"held-out {split}, greedy: pass^1 {h['before']['pass^1']:.3f} before, {h['grpo_pass^1_mean']:.3f} "
              f"after GRPO, {h['control_pass^1_mean']:.3f} after control")

if __name__ == "__main__":
    ru.run_main(main)
