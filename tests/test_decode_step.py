"""The decode-step benchmark at a small size: a replayed step is the captured step, each time and on fewer rows."""

import json
import sys
import tempfile
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))  # what the benchmark puts there itself

import decode_step as ds  # noqa: E402
import recipe_utils as ru  # noqa: E402
import rollout_benchmark as rb  # noqa: E402


@pytest.fixture(scope="module")
def captured():
    """Tasks 66 and 113 x 2 episodes (two groups, each sharing its reset prompt), the first turn's third step."""
    path = str(ru.default_tiny_checkpoint())
    tokenizer, eos = ru.load_tokenizer(path)
    scripts = rb.record_scripts(["66", "113"], tokenizer, eos, 3)
    model, tokenizer, _ = ru.load_model(path, "sink_flex")
    model.eval()
    with tempfile.TemporaryDirectory() as tmp:
        generates, _ = rb.build_trainer(model, tokenizer, ["66", "113"], 4, 2, tmp)
        return model, ds.capture(model, generates["on"], scripts, 2, 3)


def test_a_replayed_step_repeats_itself_and_its_rows_do_not_depend_on_the_others(captured):
    model, step = captured
    assert len(step["layout"].groups) == 2  # both groups read their shared keys once in this step
    replay = ds.replayer(model, ds.first_rows(step, 4))
    first, again = replay().logits, replay().logits
    assert torch.equal(first, again)  # the cache is cropped back: the second call sees the same keys
    # The first n rows alone: groups cut to those rows, and a row left alone reads its own copy of the shared keys
    # (n = 3 keeps one group beside such a row). The reference is the whole batch's rows: rows of a decode step
    # are independent.
    cut = {n: ds.first_rows(step, n) for n in (3, 2, 1)}
    assert cut[3]["layout"] is not None and len(cut[3]["layout"].own_key_buckets) == 2
    for n, kwargs in cut.items():
        torch.testing.assert_close(ds.replayer(model, kwargs)().logits, first[:n], rtol=1e-5, atol=1e-5)


def test_benchmark_reports_each_row_count_and_the_fit(tmp_path):
    result = ds.main(["--task_ids", "66", "--group_size", "2", "--reply_tokens", "4", "--capture_step", "7",
                      "--rows", "2", "1", "--repeats", "1", "--steps", "2", "--output_dir", str(tmp_path)])
    assert json.loads((tmp_path / "decode_step.json").read_text()) == json.loads(json.dumps(result))
    assert set(result["points"]) == {2, 1} and all(ms > 0 for ms in result["points"].values())
    assert result["fixed_ms"] + 2 * result["per_row_ms"] == pytest.approx(result["points"][2])
    assert "| 2 |" in (tmp_path / "decode_step.md").read_text()


def test_bad_arguments_fail_with_one_clear_error(tmp_path):
    with pytest.raises(ru.RecipeError, match="rows in 1..16"):
        ds.main(["--rows", "17", "--output_dir", str(tmp_path)])
    with pytest.raises(ru.RecipeError, match="fewer than capture_step=999"):
        ds.main(["--task_ids", "66", "--group_size", "2", "--reply_tokens", "2", "--capture_step", "999", "--rows", "2",
                 "--output_dir", str(tmp_path)])
    assert not any(tmp_path.iterdir())
