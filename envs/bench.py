"""Speed of ``Tau2Env`` with the oracle agent: ms per reset, per step, per grade, against tau2's stock grading.

Usage: ``python -m envs.bench [--domain retail] [--split base] [--tasks N] [--user JSON]``. ``--user`` picks the
user simulator (``Tau2Env`` kwargs, e.g. ``{"user": "hf", "model": PATH, "style": "transcript", "max_replies": 10}``;
default: the scripted one); the reward line says how many tasks the oracle solves against it and how episodes
ended. "step" excludes the final step; "final step, cold" is the final step with its grade the first time this
task and write sequence are graded (one full DB hash, then memoized); "grade, warm" grades the same trajectory
again, as a GRPO group revisiting a task does; "tau2 stock grade" grades it with tau2's registered environment
constructor (a DB load from disk per environment, two full DB hashes). Not a test; prints a table.
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import time

from tau2.evaluator.evaluator import EvaluationType, evaluate_simulation

from envs.oracle import OracleAgent
from envs.tasks import load_tasks
from envs.tau2_env import Tau2Env


def run(domain: str, split: str, num_tasks: int | None, user: dict | None = None) -> dict[str, list[float]]:
    env = Tau2Env(domain=domain, split=split, max_turns=100, **(user or {}))
    times: dict[str, list[float]] = {k: [] for k in ("reset", "step", "final step, cold", "grade, warm", "episode", "tau2 stock grade")}
    rewards, reasons = [], collections.Counter()
    for task_id in load_tasks(domain, split)["task_id"][:num_tasks]:
        start = time.perf_counter()
        observation, info = env.reset(options={"task_id": task_id})
        times["reset"].append(time.perf_counter() - start)
        agent, done = OracleAgent(env.task, domain), False
        while not done:
            action = agent.act(observation, info)
            step_start = time.perf_counter()
            observation, reward, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            times["final step, cold" if done else "step"].append(time.perf_counter() - step_start)
        times["episode"].append(time.perf_counter() - start)
        grade_start = time.perf_counter()
        env._grade(env.simulation)  # the grade alone, as the final step ran it
        times["grade, warm"].append(time.perf_counter() - grade_start)
        grade_start = time.perf_counter()
        evaluate_simulation(env.simulation, env.task, EvaluationType.ALL, solo_mode=False, domain=domain)
        times["tau2 stock grade"].append(time.perf_counter() - grade_start)
        rewards.append(reward)
        reasons[info["termination_reason"]] += 1
    ended = ", ".join(f"{n} {reason}" for reason, n in sorted(reasons.items()))
    print(f"{domain}/{split}: {len(rewards)} oracle episodes, {sum(r == 1.0 for r in rewards)} with reward 1.0 "
          f"(ended: {ended})")
    return times


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--domain", default="retail")
    parser.add_argument("--split", default="base")
    parser.add_argument("--tasks", type=int, default=None, help="first N tasks of the split (default: all)")
    parser.add_argument("--user", type=json.loads, default=None, help="user simulator kwargs of Tau2Env, as JSON")
    args = parser.parse_args(argv)
    times = run(args.domain, args.split, args.tasks, args.user)
    print(f"{'':20}{'mean ms':>10}{'median ms':>11}{'p90 ms':>9}{'n':>6}")
    for name, values in times.items():
        ms = sorted(v * 1000 for v in values)
        print(f"{name:20}{statistics.mean(ms):10.2f}{statistics.median(ms):11.2f}{ms[int(0.9 * (len(ms) - 1))]:9.2f}{len(ms):6}")


if __name__ == "__main__":
    main()
