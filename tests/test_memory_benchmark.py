"""recipes/memory_benchmark.py: checks before anything runs, per-point failure reporting, and its outputs."""

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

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
