"""benchmarks/memory_benchmark.py: checks before anything runs, per-point failure reporting, and its outputs."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import memory_benchmark as mb  # noqa: E402


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--presets", "gpt-oss-huge"], "unknown preset/backend ['gpt-oss-huge']"),
        (["--backends", "fast_attention"], "unknown preset/backend ['fast_attention']"),
        (["--lengths", "0"], "must be >= 1"),
        (["--presets", "qwen3-small", "--lengths", "262144"], "qwen3-small reaches 131072 positions"),
    ],
)
def test_bad_input_fails_before_anything_runs(argv, message, tmp_path):
    with pytest.raises(SystemExit, match=message.replace("[", r"\[").replace("]", r"\]")):
        mb.main([*argv, "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_sdpa_on_a_sink_model_is_reported_unsupported():
    assert mb.unsupported("gpt-oss-small", "sdpa").startswith("unsupported: GptOssForCausalLM")
    assert mb.unsupported("qwen3-small", "sdpa") is None


@pytest.mark.slow  # 33 s; the default run has the GRPO mode's subprocess points below
def test_points_run_in_subprocesses_and_a_crash_is_reported(tmp_path):
    # flex_attention has no backward on CPU: that point fails with its reason, the others still measure.
    points = mb.main(["--presets", "qwen3-small", "--backends", "eager", "flex_attention", "sink_flex",
                      "--lengths", "64", "--out", str(tmp_path)])
    status = {p.backend: p.status for p in points}
    assert status["eager"] == status["sink_flex"] == "ok"
    assert status["flex_attention"].startswith("error: NotImplementedError")
    ok = [p for p in points if p.status == "ok"]
    assert all(p.peak_gb is not None and p.step_s > 0 and p.tokens_per_s > 0 for p in ok)
    rows = json.loads((tmp_path / "memory_benchmark.json").read_text())
    assert [r["backend"] for r in rows] == ["eager", "flex_attention", "sink_flex"]
    assert (tmp_path / "memory_benchmark.csv").read_text().count("\n") == 4
    table = (tmp_path / "memory_benchmark.md").read_text()
    assert "| tokens | eager | flex_attention | sink_flex | sink_flex saving vs eager |" in table
    assert (tmp_path / "memory_benchmark.png").read_bytes()[:4] == b"\x89PNG"


def test_a_step_through_trls_fused_head_with_recomputed_experts_is_its_own_table():
    point = mb.run_point(mb.Point("gpt-oss-small", "sink_flex", 64, 1, experts="grouped_mm_recompute",
                                  lm_head="fused"), seed=0, steps=1)
    assert point.status == "ok" and point.step_s > 0 and point.peak_gb is not None
    plain = mb.Point("gpt-oss-small", "sink_flex", 64, 1, peak_gb=1.0, step_s=1.0)
    table = mb.markdown([point, plain])
    assert "**gpt-oss-small** on cpu, experts grouped_mm_recompute, TRL's fused LM head:" in table
    assert "**gpt-oss-small** on cpu: peak" in table


@pytest.mark.parametrize(
    "argv,message",
    [
        (["--episodes", "64x2+128"], "expected LENxN"),
        (["--episodes", "64x2+128x3"], "every group needs the same N"),
        (["--episodes", "64x1"], "expected LENxN"),
        (["--packing", "zipped"], "unknown --packing"),
        (["--presets", "qwen3-small", "--episodes", "262144x2"], "qwen3-small reaches 131072 positions"),
    ],
)
def test_grpo_mode_bad_input_fails_before_anything_runs(argv, message, tmp_path):
    with pytest.raises(SystemExit, match=message):
        mb.main(["--mode", "grpo", *argv, "--out", str(tmp_path)])
    assert not any(tmp_path.iterdir())


def test_synthetic_episodes():
    episodes = mb.synthetic_episodes([(100, 2), (700, 2)], 1024, seed=0)
    assert [len(e) for e in episodes] == [100, 100, 700, 700]
    assert [len(e.prompt_ids) for e in episodes] == [25, 25, 175, 175]
    long = episodes[2]
    assert long.turns == 3 and long.env_mask[:64] == [1] * 64 and long.env_mask[64:256] == [0] * 192
    assert [e.reward for e in episodes] == [0.0, 1.0, 0.0, 1.0]
    assert episodes[0].prompt_ids == episodes[1].prompt_ids != episodes[2].prompt_ids == episodes[3].prompt_ids
    assert episodes[0].completion_ids != episodes[1].completion_ids  # a group shares its prompt, nothing more


def test_grpo_mode_runs_a_trainer_step_padded_and_packed(tmp_path):
    points = mb.main(["--mode", "grpo", "--presets", "sinkmoe-small", "--backends", "sink_flex",
                      "--episodes", "48x2+160x2", "--out", str(tmp_path)])
    assert [(p.packing, p.status) for p in points] == [("padded", "ok"), ("documents", "ok"), ("packed", "ok")]
    padded, documents, packed = points
    assert padded.tokens == documents.tokens == packed.tokens == 2 * 48 + 2 * 160
    assert padded.padded_tokens == 4 * (40 + 120)  # longest prompt + longest completion, per episode
    assert padded.rows is None and documents.rows == 3  # 160 | 160 | 48 + 48
    assert packed.rows == 2  # 39 + 2 x 121 | 11 + 2 x 37: each group's prompt once (its last token per episode)
    assert all(p.checkpointing and p.peak_gb > 0 and p.step_s > 0 and p.cpu_s > 0 for p in points)
    rows = json.loads((tmp_path / "memory_benchmark.json").read_text())
    assert [r["packing"] for r in rows] == ["padded", "documents", "packed"] and rows[0]["mode"] == "grpo"
    table = (tmp_path / "memory_benchmark.md").read_text()
    assert "one MultiTurnGRPOTrainer step, activation checkpointing" in table
    header = ("| episodes | tokens (padded layout) | sink_flex padded | sink_flex documents | sink_flex packed | "
              "sink_flex packed/padded |")
    assert header in table
    assert "| 48x2 + 160x2 | 416 (640) |" in table
    assert (tmp_path / "memory_benchmark.png").read_bytes()[:4] == b"\x89PNG"


def test_lm_head_tiles_benchmark_runs_a_tile_and_marks_the_trainers(capsys):
    import lm_head_tiles

    rows = lm_head_tiles.main(["--vocab", "300", "--hidden", "8", "--tokens", "600", "--tile_tokens", "4096"])
    assert [r["tile_tokens"] for r in rows] == [4096] and rows[0]["peak_gb"] >= 0 and rows[0]["s"] >= 0
    assert "| 4096 (the trainers' tile) |" in capsys.readouterr().out  # 300 logits a token: TRL's 4096 stays
    small = lm_head_tiles.point(300, 8, 600, 256)  # in this process: the worker's measurement itself
    assert small["tile_tokens"] == 256 and small["peak_gb"] >= 0
    with pytest.raises(SystemExit, match="must be >= 1"):
        lm_head_tiles.main(["--tile_tokens", "0"])
