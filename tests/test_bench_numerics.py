"""benchmarks/bench_numerics.py: its fp64 reference is right, the measured errors rank as documented, bad input fails."""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

from bench_numerics import (  # noqa: E402
    attention_errors,
    logprob_agreement,
    main,
    make_inputs,
    reference_attention,
    visible_mask,
)
from sink_reference import reference_attention as oracle_attention  # noqa: E402
from sink_reference import reference_visible  # noqa: E402

# a small sliding case with a prefix; GQA 4/2
CASE = dict(batch=1, heads=4, kv_heads=2, length=96, head_dim=32, window=32, prefix=8, seed=0)


def _softmax_with_sink(q, k, v, sinks, visible, scale):
    """Independent of the module: torch.softmax over [scores, sink], then drop the sink column."""
    groups = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(groups, 1), v.repeat_interleave(groups, 1)
    scores = (q @ k.transpose(-1, -2) * scale).masked_fill(~visible, float("-inf"))
    sink = sinks[None, :, None, None].expand(*scores.shape[:-1], 1)
    probs = torch.softmax(torch.cat([scores, sink], -1), -1)[..., :-1]
    return probs @ v, probs.sum(-1)


@pytest.mark.parametrize("window", [None, 32])
def test_reference_matches_dense_softmax_with_sink(window):
    q, k, v, sinks, _ = make_inputs(2, 4, 2, 80, 16, seed=1, dtype=torch.float64, device="cpu")
    visible = visible_mask(80, window, 8)
    out, lse, scale = reference_attention(q, k, v, sinks, visible, 16**-0.5)
    want_out, want_scale = _softmax_with_sink(q, k, v, sinks, visible, 16**-0.5)
    torch.testing.assert_close(out, want_out, rtol=0, atol=1e-12)
    torch.testing.assert_close(scale, want_scale, rtol=0, atol=1e-12)
    # the LSE of the visible scores, and the mask agree with the shared test oracle too
    groups = q.shape[1] // k.shape[1]
    scores = (q @ k.repeat_interleave(groups, 1).transpose(-1, -2) * 16**-0.5).masked_fill(~visible, float("-inf"))
    torch.testing.assert_close(lse, torch.logsumexp(scores, -1), rtol=0, atol=1e-12)
    assert torch.equal(visible[None, None], reference_visible(80, 80, window=window, prefix=8))
    torch.testing.assert_close(out, oracle_attention(q, k, v, visible, sinks, 16**-0.5), rtol=0, atol=1e-12)


def _backend_error_vs_oracle(sink_mean=0.0):
    """sink_flex's own forward on the benchmark's rounded inputs, against the tests' fp64 oracle (not the benchmark's
    arithmetic): (max, mean) abs output error, and the same for the oracle rounded to bf16 (the floor)."""
    from modeling_sinkmoe.sink_flex import sink_flex_attention_forward

    b, h, hkv, s, d = CASE["batch"], CASE["heads"], CASE["kv_heads"], CASE["length"], CASE["head_dim"]
    q, k, v, sinks, _ = make_inputs(b, h, hkv, s, d, 0, torch.bfloat16, "cpu", sink_mean=sink_mean)
    visible = reference_visible(s, s, window=CASE["window"], prefix=CASE["prefix"])
    ref = oracle_attention(q, k, v, visible, sinks, d**-0.5).transpose(1, 2)
    module = type("M", (), {"config": type("C", (), {"visible_prefix_length": CASE["prefix"]})()})()
    with torch.no_grad():
        out, _ = sink_flex_attention_forward(module, q, k, v, None, scaling=d**-0.5, sliding_window=CASE["window"],
                                             s_aux=sinks)
    err, floor = (out.double() - ref).abs(), (ref.to(torch.bfloat16).double() - ref).abs()
    return (err.max().item(), err.mean().item()), (floor.max().item(), floor.mean().item())


def test_sink_flex_bf16_error_within_issue3_standard_of_eager():
    eager = attention_errors("eager", **CASE)["errors"]
    ours = attention_errors("sink_flex", **CASE)["errors"]
    (own_max, own_mean), (floor_max, floor_mean) = _backend_error_vs_oracle()
    # the benchmark reports the backend's error, measured here independently against the tests' oracle
    assert ours["out"][0] == pytest.approx(own_max, rel=1e-6) and ours["out"][1] == pytest.approx(own_mean, rel=1e-6)
    for q in ("out", "dq", "dk", "dv", "dsink"):
        for i in (0, 1):  # max and mean
            assert ours[q][i] <= 1.5 * eager[q][i], (q, ours[q], eager[q])
    # sink_flex computes in fp32 and rounds once: its output error is the bf16 rounding floor (measured: equal)
    assert own_max <= 1.01 * floor_max and own_mean <= 1.01 * floor_mean, (own_max, own_mean, floor_max, floor_mean)
    assert eager["out"][1] > 1.5 * floor_mean  # the test can tell a worse kernel from the floor


def test_lse_rounded_to_bf16_has_larger_error():
    # sinks near the LSE (mean 5 for ~log(32) + 0.5 visible mass) are where the sink scale matters most
    (_, own_mean), (_, floor_mean) = _backend_error_vs_oracle(sink_mean=5.0)
    rounded = attention_errors("lse_rounded_to_bf16", **CASE, sink_mean=5.0)["errors"]
    ours = attention_errors("sink_flex", **CASE, sink_mean=5.0)["errors"]
    # both against the fp64 reference: rounding the LSE first costs ~1.8x the output mean error (assert 1.3x)
    assert rounded["out"][1] > 1.3 * own_mean and own_mean <= 1.01 * floor_mean, (rounded["out"], own_mean)
    assert ours["out"][1] == pytest.approx(own_mean, rel=1e-6)


def test_flex_attention_reports_unavailable_on_cpu():
    res = attention_errors("flex_attention", **CASE, device="cpu")
    assert res["status"].startswith("unavailable:") and "CPU" in res["status"] and not res["errors"]


def test_sink_flex_rollout_training_agreement_fp32():
    res = logprob_agreement("sinkmoe_tiny", "sink_flex", prompt_len=20, new_tokens=12, seed=0, dtype="fp32")
    assert res["status"] == "ok" and res["tokens"] == 12
    assert res["max_abs"] < 1e-4, res


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--backends", "nope"], "unknown backend 'nope'"),
        (["--presets", "nope"], "unknown preset 'nope'"),
        (["--lengths", "256", "0"], "--lengths must be positive"),
        (["--lengths", "-4"], "--lengths must be positive"),
        (["--windows", "0"], "window must be 'full' or a positive integer"),
        (["--heads", "6", "--kv-heads", "4"], "must divide --heads"),
    ],
)
def test_cli_rejects_bad_input_before_running(argv, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([*argv, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # nothing ran, nothing written


def test_functions_reject_bad_input():
    with pytest.raises(ValueError, match="unknown backend 'sdpa'"):
        attention_errors("sdpa", **CASE)
    with pytest.raises(ValueError, match="length must be > 0"):
        attention_errors("sink_flex", **{**CASE, "length": 0})
    with pytest.raises(ValueError, match="unknown preset"):
        logprob_agreement("llama_70b", "sink_flex")
    with pytest.raises(ValueError, match="unknown backend"):
        logprob_agreement("sinkmoe_tiny", "lse_rounded_to_bf16")


def test_cli_writes_json_csv_and_tables(tmp_path, capsys):
    report = main(
        [
            "--lengths",
            "64",
            "--windows",
            "16",
            "--prefix",
            "4",
            "--heads",
            "2",
            "--kv-heads",
            "1",
            "--head-dim",
            "16",
            "--skip-logprob",
            "--out",
            str(tmp_path),
        ]
    )
    assert (tmp_path / "numerics.json").exists()
    lines = (tmp_path / "numerics.csv").read_text().strip().splitlines()
    assert lines[0].startswith("section,backend,case,dtype,length,quantity,max_abs,mean_abs,status")
    assert len(lines) - 1 == len(report["rows"])
    out = capsys.readouterr().out
    assert "| sink_flex | sliding16+prefix4 | 64 |" in out and "unavailable:" in out


@pytest.mark.cuda
def test_cuda_sink_scale_error_10x_below_transformers_flex():
    """Issue 7's target, where both run. Never run in the session that wrote it (no GPU): unverified."""
    case = {**CASE, "length": 1024, "window": 128, "device": "cuda", "sink_mean": 5.0}
    flex = attention_errors("flex_attention", **case)
    ours = attention_errors("sink_flex", **case)
    assert flex["status"] == "ok" and ours["status"] == "ok", (flex["status"], ours["status"])
    assert 10 * ours["errors"]["scale"][0] <= flex["errors"]["scale"][0], (ours["errors"], flex["errors"])
