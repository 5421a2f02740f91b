"""The attention-speed benchmark runs and reports every kernel at a small size (timings are not asserted)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))

import attention_speed  # noqa: E402


def test_reports_every_kernel_and_the_ratios(capsys):
    (row,) = attention_speed.main(["--lengths", "64", "--heads", "4", "--kv-heads", "2", "--head-dim", "8",
                                   "--repeats", "1"])
    assert row["length"] == 64 and all(row[k] > 0 for k in ("sdpa", "sink_flex_no_sinks", "sink_flex_sinks"))
    assert row["sinks_over_sdpa"] == pytest.approx(row["sink_flex_sinks"] / row["sdpa"], rel=0.05, abs=0.01)
    assert "| 64 |" in capsys.readouterr().out


def test_bad_shapes_are_refused():
    with pytest.raises(SystemExit):
        attention_speed.main(["--heads", "3", "--kv-heads", "2"])
