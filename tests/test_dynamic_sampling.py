"""Dynamic sampling (trainer/sampling.py): flat groups are rolled out again on drawn tasks, groups with signal are
kept as they are, the budget bounds the rounds, and the draw follows which tasks had mixed outcomes."""

import numpy as np
import pytest

from trainer.episode import Episode
from trainer.sampling import DynamicSampler, is_flat


def episode(task_id: str, reward: float, reason: str = "complete") -> Episode:
    e = Episode(row={"task_id": task_id}, prompt_ids=[1])
    e.finish(reason, reward, graded=reason == "complete")  # as the rollout finishes an episode the env ended
    return e


class FakeRollout:
    """Stands in for the rollout worker: task "never" always scores 0, "always" 1, "mixed" alternates."""

    def __init__(self):
        self.calls = []

    def __call__(self, rows):
        self.calls.append([r["task_id"] for r in rows])
        score = {"never": lambda i: 0.0, "always": lambda i: 1.0, "mixed": lambda i: float(i % 2)}
        return [episode(r["task_id"], score[r["task_id"]](i)) for i, r in enumerate(rows)]


def batch(*tasks, g=4):
    rows = [{"task_id": t} for t in tasks for _ in range(g)]
    return rows, FakeRollout()(rows)


def test_flat_groups_are_rolled_out_again_and_groups_with_signal_are_kept():
    rows, episodes = batch("never", "mixed")
    kept = episodes[4:]
    run = FakeRollout()
    sampler = DynamicSampler([{"task_id": "mixed"}], group_size=4, max_rounds=2, seed=0)
    rows, episodes, flat_left, stats = sampler.refill(rows, episodes, run, step=0)
    assert [r["task_id"] for r in rows] == ["mixed"] * 8
    assert episodes[4:] == kept  # the group with signal is the same episodes, untouched
    assert not is_flat(episodes[:4]) and flat_left == []
    assert run.calls == [["mixed"] * 4]  # one round, only the flat group's rollouts
    assert stats == {"sampling/flat_groups_first": 0.5, "sampling/flat_groups_left": 0.0,
                     "sampling/resampled_episodes": 4.0}


def test_rounds_are_bounded_and_groups_still_flat_are_reported():
    rows, episodes = batch("always", "never")
    run = FakeRollout()
    sampler = DynamicSampler([{"task_id": "never"}, {"task_id": "always"}], group_size=4, max_rounds=3, seed=0)
    rows, episodes, flat_left, stats = sampler.refill(rows, episodes, run, step=0)
    assert len(run.calls) == 3 and flat_left == list(range(8))
    assert stats["sampling/flat_groups_left"] == 1.0 and stats["sampling/resampled_episodes"] == 24.0
    none = DynamicSampler([{"task_id": "mixed"}], group_size=4, max_rounds=0, seed=0)
    rows, episodes = batch("never", "mixed")
    _, _, flat_left, _ = none.refill(rows, episodes, FakeRollout(), step=0)
    assert flat_left == [0, 1, 2, 3]


def test_failed_episodes_do_not_count_as_signal():
    group = [episode("t", 1.0), episode("t", 1.0), episode("t", 0.0, "user_error"), episode("t", 0.0, "env_timeout")]
    assert is_flat(group)  # the only differing rewards are faults, which TRL leaves out of the baseline
    assert not is_flat([episode("t", 1.0), episode("t", 0.0), episode("t", 0.0, "user_error")])
    assert is_flat([episode("t", 0.5), episode("t", 0.0, "env_error")])  # one scored episode: no group baseline


def test_draws_follow_the_tasks_whose_groups_had_signal():
    sampler = DynamicSampler([{"task_id": "never"}, {"task_id": "mixed"}], group_size=4, max_rounds=1, seed=0)
    assert sampler.weights() == pytest.approx([0.5, 0.5])  # the prior: nothing seen yet
    for step in range(4):
        rows, episodes = batch("never", "mixed")
        sampler.refill(rows, episodes, FakeRollout(), step=step)
    w = sampler.weights()
    assert w[1] > 3 * w[0]
    rng_same = [DynamicSampler([{"task_id": str(i)} for i in range(5)], 2, 1, seed=7) for _ in range(2)]
    runs = [FakeRolloutIds() for _ in range(2)]
    for s, r in zip(rng_same, runs, strict=True):
        s.refill([{"task_id": "x"}] * 2, [episode("x", 0.0)] * 2, r, step=3)
    assert runs[0].calls == runs[1].calls  # same seed and step, same draw


class FakeRolloutIds(FakeRollout):
    def __call__(self, rows):
        self.calls.append([r["task_id"] for r in rows])
        return [episode(r["task_id"], float(i % 2)) for i, r in enumerate(rows)]


def test_groups_must_not_span_processes_or_tasks():
    sampler = DynamicSampler([{"task_id": "mixed"}], group_size=4, max_rounds=1, seed=0)
    rows, episodes = batch("never", "mixed")
    with pytest.raises(ValueError, match="whole number of groups"):
        sampler.refill(rows[:6], episodes[:6], FakeRollout(), step=0)
    rows[1] = {"task_id": "other"}
    with pytest.raises(ValueError, match="not one task's group"):
        sampler.refill(rows, episodes, FakeRollout(), step=0)
    with pytest.raises(ValueError, match="at least 2"):
        DynamicSampler([{"task_id": "a"}], group_size=1, max_rounds=1, seed=0)


def test_every_process_runs_the_same_rounds():
    # A process with no flat group still joins a round another process needs (with no episode of its own).
    rows, episodes = batch("mixed")
    run = FakeRollout()
    sampler = DynamicSampler([{"task_id": "mixed"}], group_size=4, max_rounds=2, seed=0,
                             any_process=lambda flag: True)
    _, out, flat_left, _ = sampler.refill(rows, episodes, run, step=0)
    assert run.calls == [[], []] and out == episodes and flat_left == []
    assert np.isclose(sampler.weights().sum(), 1.0)


def test_a_shaped_reward_never_reaches_the_task_reward_metrics():
    from accelerate import Accelerator

    from trainer.metrics import EpisodeMetrics, episode_record, step_line

    episodes = [episode("t", 1.0), episode("t", 0.25), episode("t", 0.0)]
    episodes[0].info = {"task_reward": 1.0}
    episodes[1].info = {"task_reward": 0.0}  # shaped: partial credit for gold actions, tau2 said 0
    episodes[2].finish("max_turns")
    metrics = EpisodeMetrics(Accelerator(cpu=True), 1.0, 8)
    train = metrics.compute(episodes, "train")
    assert train["episode/reward_mean"] == pytest.approx(1.25 / 3)  # what the advantages see
    assert train["episode/task_reward_mean"] == pytest.approx(1 / 3) and train["episode/success_rate"] == pytest.approx(1 / 3)
    assert train["episode/task_reward_se"] == pytest.approx(np.std([1, 0, 0], ddof=1) / np.sqrt(3))
    assert list(metrics.window) == [1.0, 0.0, 0.0]  # the trajectory reward proxy is tau2's too
    evaluation = metrics.compute(episodes, "eval")
    assert evaluation["traces/val_reward_mean@1"] == pytest.approx(1 / 3)
    assert episode_record(episodes[1], 0, "train", 0)["task_reward"] == 0.0
    line = step_line({**train, "step": 1}, 2)
    assert "reward 0.333 | shaped 0.417 | success 0.33" in line
    unshaped = [episode("t", 1.0), episode("t", 0.0)]
    assert "shaped" not in step_line({**metrics.compute(unshaped, "train"), "step": 1}, 2)


def test_extra_groups_rolled_out_beside_the_batch_replace_its_flat_groups_in_the_same_pass():
    run = FakeRollout()
    sampler = DynamicSampler([{"task_id": "mixed"}], group_size=4, max_rounds=2, seed=0, extra_groups=3)
    rows, _ = batch("never", "mixed", "always")
    out_rows, episodes, flat_left, stats = sampler.sample(rows, run, step=0)
    assert run.calls == [["never"] * 4 + ["mixed"] * 4 + ["always"] * 4 + ["mixed"] * 12]  # one pass, no refill
    assert len(out_rows) == len(episodes) == 12 and flat_left == []
    assert [r["task_id"] for r in out_rows] == ["mixed"] * 12 and not any(is_flat(episodes[i:i + 4])
                                                                         for i in (0, 4, 8))
    assert stats == {"sampling/flat_groups_first": 2 / 3, "sampling/flat_groups_left": 0.0,
                     "sampling/resampled_episodes": 0.0, "sampling/extra_groups_used": 2.0}
    # every group rolled out counts towards the weights, the unused extra included
    assert sampler.groups == {"never": 1, "mixed": 4, "always": 1} and sampler.mixed["mixed"] == 4


def test_extra_groups_that_are_flat_are_never_used():
    sampler = DynamicSampler([{"task_id": "always"}], group_size=4, max_rounds=1, seed=0, extra_groups=2)
    run = FakeRollout()
    rows = [{"task_id": "never"}] * 4
    out_rows, episodes, flat_left, stats = sampler.sample(rows, run, step=5)
    assert run.calls[0] == ["never"] * 4 + ["always"] * 8
    assert stats["sampling/extra_groups_used"] == 0.0 and flat_left == [0, 1, 2, 3]  # the refill was flat too
    assert len(run.calls) == 2 and sampler.groups["always"] == 3  # two extras and one refill, all counted
    with pytest.raises(ValueError, match="extra_groups"):
        DynamicSampler([{"task_id": "x"}], group_size=4, max_rounds=1, seed=0, extra_groups=-1)


def test_without_extra_groups_sample_is_one_rollout_then_refill():
    tasks = [{"task_id": "mixed"}, {"task_id": "never"}]
    rows = [{"task_id": t} for t in ("never", "mixed") for _ in range(4)]
    results = []
    for how in ("sample", "refill"):
        sampler, run = DynamicSampler(tasks, group_size=4, max_rounds=2, seed=3), FakeRollout()
        if how == "sample":
            out = sampler.sample(rows, run, step=2)
        else:
            out = sampler.refill(rows, run(rows), run, step=2)
        results.append(([r["task_id"] for r in out[0]], [e.reward for e in out[1]], out[2], run.calls))
    assert results[0] == results[1]
