"""The attention-speed benchmark runs and reports every kernel at a small size (timings are not asserted)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import attention_speed  # noqa: E402


def test_times_each_variant_with_its_inputs_and_reports_them(capsys, monkeypatch):
    """Each variant runs `repeats` times on the requested shapes: sink_flex with the sinks (and their gradient),
    sink_flex without, SDPA; the table prints the measured times."""
    from modeling_sinkmoe import sink_flex

    calls, real = [], sink_flex.sink_flex_attention_forward

    def spy(module, q, k, v, mask, s_aux=None, **kwargs):
        calls.append((tuple(q.shape), tuple(k.shape), None if s_aux is None else tuple(s_aux.shape)))
        return real(module, q, k, v, mask, s_aux=s_aux, **kwargs)

    monkeypatch.setattr(sink_flex, "sink_flex_attention_forward", spy)
    (row,) = attention_speed.main(["--lengths", "64", "--heads", "4", "--kv-heads", "2", "--head-dim", "8",
                                   "--repeats", "2"])
    q, kv = (1, 4, 64, 8), (1, 2, 64, 8)
    assert calls == [(q, kv, None)] * 2 + [(q, kv, (4,))] * 2
    assert row["length"] == 64 and all(row[k] > 0 for k in ("sdpa", "sink_flex_no_sinks", "sink_flex_sinks"))
    out = capsys.readouterr().out
    assert f"| 64 | {row['sdpa']:.3f} | {row['sink_flex_no_sinks']:.3f} | {row['sink_flex_sinks']:.3f} |" in out


def test_bad_shapes_are_refused():
    with pytest.raises(SystemExit):
        attention_speed.main(["--heads", "3", "--kv-heads", "2"])


def test_decode_steps_time_one_query_over_the_cached_keys(capsys, monkeypatch):
    """`--decode`: every variant sees one query per sequence over all cached keys, without grad."""
    from modeling_sinkmoe import sink_flex

    calls, real = [], sink_flex.sink_flex_attention_forward

    def spy(module, q, k, v, mask, s_aux=None, **kwargs):
        import torch

        calls.append((tuple(q.shape), tuple(k.shape), s_aux is not None, torch.is_grad_enabled()))
        return real(module, q, k, v, mask, s_aux=s_aux, **kwargs)

    from transformers.integrations import sdpa_attention

    theirs, real_theirs = [], sdpa_attention.sdpa_attention_forward
    monkeypatch.setattr(sink_flex, "sink_flex_attention_forward", spy)
    monkeypatch.setattr(sdpa_attention, "sdpa_attention_forward",
                        lambda *a, **kw: theirs.append(tuple(a[1].shape)) or real_theirs(*a, **kw))
    (row,) = attention_speed.main(["--decode", "--lengths", "40", "--heads", "4", "--kv-heads", "2", "--head-dim", "8",
                                   "--repeats", "1", "--batch", "3"])
    assert theirs == [(3, 4, 1, 8)] * 50
    assert set(calls) == {((3, 4, 1, 8), (3, 2, 40, 8), False, False), ((3, 4, 1, 8), (3, 2, 40, 8), True, False)}
    assert len(calls) == 2 * 50 and row["batch"] == 3 and row["sdpa"] > 0
    ratio = row["sink_flex_sinks"] / row["transformers_sdpa"]  # of the times rounded to 1e-4 ms
    rounding = ratio * (5e-5 / row["transformers_sdpa"] + 5e-5 / row["sink_flex_sinks"])
    assert row["sinks_over_transformers_sdpa"] == pytest.approx(ratio, abs=0.005 + rounding)
    assert f"| 40 | {row['sdpa']:.3f} | {row['transformers_sdpa']:.3f} |" in capsys.readouterr().out


def test_a_shared_decode_mask_is_built_once_and_reused(monkeypatch):
    from modeling_sinkmoe import sink_flex

    masks, real = [], sink_flex.sink_flex_attention_forward

    def spy(module, q, k, v, mask, s_aux=None, **kwargs):
        masks.append(mask)
        return real(module, q, k, v, mask, s_aux=s_aux, **kwargs)

    monkeypatch.setattr(sink_flex, "sink_flex_attention_forward", spy)
    (row,) = attention_speed.main(["--decode", "--shared-mask", "--lengths", "40", "--heads", "4", "--kv-heads", "2",
                                   "--head-dim", "8", "--repeats", "1"])
    assert len({id(m) for m in masks}) == 1 and isinstance(masks[0], sink_flex.SinkFlexMask) and row["shared_mask"]


def test_grouped_decode_runs_the_shared_prefix_kernel_over_copied_keys(monkeypatch):
    """`--decode --groups 2`: rows 0, 2 and 1, 3 hold copies of their group's first 3/4 of keys, and sink_flex decodes
    them reading each group's copy once."""
    from modeling_sinkmoe.sink_flex import attention

    seen, real = [], attention.flash_shared_prefix

    def spy(q, k, v, mask, layout, *rest):
        seen.append(([(rows.tolist(), source, k0, k1) for rows, source, k0, k1 in layout.groups],
                     bool((k[2, :, :30] == k[0, :, :30]).all()), bool((k[2, :, 30:] == k[0, :, 30:]).all())))
        return real(q, k, v, mask, layout, *rest)

    monkeypatch.setattr(attention, "flash_shared_prefix", spy)
    (row,) = attention_speed.main(["--decode", "--shared-mask", "--lengths", "40", "--heads", "4", "--kv-heads", "2",
                                   "--head-dim", "8", "--repeats", "1", "--batch", "4", "--groups", "2"])
    assert len(seen) == 2 * 50 and all(s == ([([0, 2], 0, 0, 30), ([1, 3], 1, 0, 30)], True, False) for s in seen)
    assert row["groups"] == 2 and row["sdpa"] > 0
    with pytest.raises(SystemExit):
        attention_speed.main(["--decode", "--batch", "3", "--groups", "2"])


def test_padded_decode_gives_each_row_its_padding(monkeypatch):
    """`--decode --padded`: row r of 4 is left-padded by r * 40 // 8 keys, for sink_flex as a padding mask and for
    SDPA as a boolean mask over the same keys."""
    import torch

    from modeling_sinkmoe import sink_flex

    paddings, sdpa_masks = [], []
    real, real_sdpa = sink_flex.sink_flex_attention_forward, torch.nn.functional.scaled_dot_product_attention

    def spy(module, q, k, v, mask, s_aux=None, **kwargs):
        paddings.append(mask.padding)
        return real(module, q, k, v, mask, s_aux=s_aux, **kwargs)

    def spy_sdpa(*args, attn_mask=None, **kwargs):
        sdpa_masks.append(attn_mask)
        return real_sdpa(*args, attn_mask=attn_mask, **kwargs)

    monkeypatch.setattr(sink_flex, "sink_flex_attention_forward", spy)
    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy_sdpa)
    (row,) = attention_speed.main(["--decode", "--padded", "--lengths", "40", "--heads", "4", "--kv-heads", "2",
                                   "--head-dim", "8", "--repeats", "1", "--batch", "4"])
    assert row["padded"] and len(paddings) == 2 * 50
    assert [int((~p).sum()) for p in paddings[0]] == [0, 5, 10, 15]
    assert len(sdpa_masks) == 2 * 50 and all(torch.equal(m[:, 0, 0], paddings[0]) for m in sdpa_masks)
    with pytest.raises(SystemExit):
        attention_speed.main(["--padded", "--lengths", "40"])


def test_tree_mode_times_a_packed_row_on_both_kernels(capsys, monkeypatch):
    """`--tree`: sink_flex sees one prefix-tree row (shared quarter once, two branches) with the kernel it picks and
    with the blockwise kernel forced; SDPA sees each episode alone."""
    from modeling_sinkmoe import sink_flex

    calls, real = [], sink_flex.sink_flex_attention_forward

    def spy(module, q, k, v, mask, s_aux=None, **kwargs):
        calls.append((q.shape[2], type(mask).__name__, s_aux is not None, module.config.sink_flex_kernel))
        return real(module, q, k, v, mask, s_aux=s_aux, **kwargs)

    monkeypatch.setattr(sink_flex, "sink_flex_attention_forward", spy)
    (row,) = attention_speed.main(["--tree", "--lengths", "64", "--heads", "4", "--kv-heads", "2", "--head-dim", "8",
                                   "--repeats", "1"])
    assert row["row_tokens"] == 16 + 2 * 48
    assert calls == [(112, "PrefixTreeBlockMask", False, "auto"), (112, "PrefixTreeBlockMask", True, "auto"),
                     (112, "PrefixTreeBlockMask", True, "blockwise")]
    assert all(row[k] > 0 for k in ("sdpa", "sink_flex_sinks", "blockwise_sinks"))
    assert f"| 64 (112) | {row['sdpa']:.3f} |" in capsys.readouterr().out


def test_window_mode_times_a_sliding_layer_on_both_kernels(capsys, monkeypatch):
    """`--window`: sink_flex gets the window (auto kernel: flash on band parts) and the forced blockwise kernel, with
    gradients; the table prints both."""
    from modeling_sinkmoe import sink_flex
    from modeling_sinkmoe.sink_flex import attention

    calls, real = [], sink_flex.sink_flex_attention_forward
    ran, real_blockwise = [], attention.blockwise_attention

    def spy(module, q, k, v, mask, s_aux=None, **kwargs):
        calls.append((kwargs.get("sliding_window"), s_aux is not None, module.config.sink_flex_kernel))
        return real(module, q, k, v, mask, s_aux=s_aux, **kwargs)

    monkeypatch.setattr(sink_flex, "sink_flex_attention_forward", spy)
    monkeypatch.setattr(attention, "blockwise_attention", lambda *a, **kw: ran.append(1) or real_blockwise(*a, **kw))
    (row,) = attention_speed.main(["--window", "16", "--lengths", "100", "--heads", "4", "--kv-heads", "2",
                                   "--head-dim", "8", "--repeats", "1"])
    assert calls == [(16, False, "auto"), (16, True, "auto"), (16, True, "blockwise")]
    assert len(ran) == 1  # only the forced run is blockwise
    assert row["window"] == 16 and f"| 100 | {row['sdpa']:.3f} |" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        attention_speed.main(["--window", "16", "--decode"])
    calls.clear()
    ran.clear()
    (row,) = attention_speed.main(["--tree", "--window", "16", "--lengths", "64", "--heads", "4", "--kv-heads", "2",
                                   "--head-dim", "8", "--repeats", "1"])  # a sliding layer's packed row
    assert row["window"] == 16 and len(ran) == 1 and [c[2] for c in calls] == ["auto", "auto", "blockwise"]
