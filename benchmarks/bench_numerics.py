"""Numerics benchmark of the attention backends: bf16 error against an fp64 reference, and rollout/training agreement.

Issue 7's numerics half. Two measurements, both importable (``from bench_numerics import attention_errors,
logprob_agreement, main``) so ``memory_benchmark.py`` can call them:

* :func:`attention_errors` -- one attention call on random inputs (q/k/v in the chosen dtype, learned sink logits
  per head), per backend: max and mean abs error of the output, the LSE (where the backend exposes one), the sink
  scale ``sigmoid(lse - s_h)`` (the share of softmax mass the visible keys keep) and the q/k/v/sink gradients for a
  fixed random output gradient, against a dense fp64 eager reference (:func:`reference_attention`, written here,
  independent of the backends; the test checks it against ``torch.softmax`` over ``[scores, sink]``).
* :func:`logprob_agreement` -- a tiny random-init model samples tokens with a KV cache (the rollout path), then one
  training-style forward (no cache, full sequence, grad enabled) re-scores them; max / mean abs difference of the
  two logprobs of the same sampled tokens, per backend and dtype.

Backends: ``eager`` = transformers' gpt-oss ``eager_attention_forward`` (what users fall back to; it runs the whole
softmax in the input dtype), ``sink_flex`` = this project's backend, ``flex_attention`` = transformers' own
``flex_attention_forward``. Two diagnostic rows are *not* backends: ``fp64_rounded`` is the reference rounded to the
input dtype (the error floor of any kernel that returns that dtype), and ``lse_rounded_to_bf16`` takes sink_flex's
exact fp32 (un-sinked) blockwise output and LSE and applies the sink renormalization with the LSE rounded to bf16
first, isolating that one step of transformers' flex (``lse = lse.to(value.dtype)`` before the renormalization) on
CPU. It emulates one step, not transformers' kernel (whose own output rounding and bf16 renormalization come on top).

Derived columns, stated so they are not over-read: eager forms no LSE, so its ``lse`` is the logsumexp of its
input-dtype scores and its ``scale`` is the sum of its input-dtype probabilities; sink_flex's ``lse`` is the fp32 LSE
of the kernel its forward selects and its ``scale`` is the fp32 factor it applies (never rounded); ``fp64_rounded``'s
``scale`` is rounded to the input dtype, hence larger than sink_flex's.

    python benchmarks/bench_numerics.py --lengths 256 1024 --dtype bf16 --out outputs/numerics

Writes ``<out>/numerics.json`` and ``<out>/numerics.csv`` (one row per backend x case x quantity) and prints markdown
tables.

Runs only on CUDA (guarded, untested here): transformers' ``flex_attention`` with sinks. On CPU it raises
``ValueError: Attention sinks cannot be run on CPU with flex attention. Please switch to a different device, e.g.
CUDA`` (transformers 5.27, because it cannot get the LSE from CPU flex), so its rows read ``unavailable: ...``. On
CUDA sink_flex's default kernel is compiled FlexAttention, also untested here; on CPU it is the blockwise kernel.

Left out: padding and packed-sequence masks (the kernel tests cover their exactness), fp16-specific overflow
studies, timing (``memory_benchmark.py`` does that), and real checkpoints (no hub here; random init only).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from types import SimpleNamespace

import torch

BACKENDS = ("eager", "sink_flex", "flex_attention")
# not backends: ``fp64_rounded`` is the fp64 reference rounded to the input dtype (the floor any kernel that returns
# that dtype sits on); ``lse_rounded_to_bf16`` emulates one step of transformers' flex (see the module docstring)
DIAGNOSTICS = ("fp64_rounded", "lse_rounded_to_bf16")
QUANTITIES = ("out", "lse", "scale", "dq", "dk", "dv", "dsink")
DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}


# ----------------------------------------------------------------------------------------------------------------
# Model presets for the rollout/training agreement (config factories, as memory_benchmark's PRESETS)


# 0.02-scale init leaves attention near uniform and logits ~0.16: nothing for the kernels to disagree on.
TINY = dict(vocab_size=512, hidden_size=64, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
            num_key_value_heads=2, head_dim=16, num_local_experts=4, num_experts_per_tok=2, sliding_window=16,
            layer_types=["sliding_attention", "full_attention"], initializer_range=0.1)


def sinkmoe_tiny():
    """SinkMoe with a visible prefix (4) and a sliding window (16) shorter than the default sequence (32 + 32)."""
    from modeling_sinkmoe import SinkMoeConfig

    return SinkMoeConfig(**TINY, visible_prefix_length=4)


def gpt_oss_tiny():
    """transformers' GptOss, same shape, sliding window 16 (no visible prefix: gpt-oss has none)."""
    from transformers import GptOssConfig

    return GptOssConfig(**TINY)


PRESETS = {"sinkmoe_tiny": sinkmoe_tiny, "gpt_oss_tiny": gpt_oss_tiny}


# ----------------------------------------------------------------------------------------------------------------
# fp64 reference


def visible_mask(length: int, window: int | None, prefix: int, device=None) -> torch.Tensor:
    """[S, S] bool: causal AND (key > query - window OR key < prefix); transformers' eager window convention."""
    q = torch.arange(length, device=device)[:, None]
    k = torch.arange(length, device=device)[None, :]
    visible = k <= q
    if window is not None:
        visible &= (k > q - window) | (k < prefix)
    return visible


def reference_attention(q, k, v, sinks, visible, scale):
    """Dense fp64 eager attention with a zero-value sink column. q [B, H, S, D], k/v [B, Hkv, S, D], sinks [H].

    Returns ``(out [B, H, S, D], lse [B, H, S], scale [B, H, S])`` in fp64, differentiable; ``lse`` is the
    log-sum-exp of the visible scores (without the sink), ``scale = sigmoid(lse - s_h)``. Every row sees its own
    key (causal), so no row is empty.
    """
    q, k, v, sinks = q.double(), k.double(), v.double(), sinks.double()
    groups = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(groups, 1), v.repeat_interleave(groups, 1)
    scores = (q @ k.transpose(-1, -2) * scale).masked_fill(~visible, float("-inf"))
    lse = torch.logsumexp(scores, -1)
    total = torch.logaddexp(lse, sinks[None, :, None])  # log(sum exp(visible) + exp(sink))
    out = torch.exp(scores - total[..., None]) @ v  # the sink's value is zero: it only enlarges the denominator
    return out, lse, torch.sigmoid(lse - sinks[None, :, None])


# ----------------------------------------------------------------------------------------------------------------
# Backends: each returns (out [B, S, H, D], lse [B, H, S] | None, scale [B, H, S] | None), differentiable in q/k/v/sinks


class _StandIn:
    """The attributes of an attention module the attention functions read (gpt-oss eager: sinks, groups)."""

    def __init__(self, sinks, groups, prefix):
        self.sinks, self.num_key_value_groups, self.training = sinks, groups, True
        self.config = SimpleNamespace(visible_prefix_length=prefix, sink_flex_kernel=None)


def _run_eager(q, k, v, sinks, window, prefix, scale):
    from transformers.models.gpt_oss.modeling_gpt_oss import eager_attention_forward, repeat_kv

    visible = visible_mask(q.shape[2], window, prefix, q.device)
    # the additive mask transformers builds for eager: 0 where visible, dtype-min elsewhere
    additive = torch.zeros(visible.shape, dtype=q.dtype, device=q.device).masked_fill(
        ~visible, torch.finfo(q.dtype).min
    )
    module = _StandIn(sinks, q.shape[1] // k.shape[1], prefix)
    out, probs = eager_attention_forward(module, q, k, v, additive[None, None], scaling=scale)
    # eager never forms an LSE; this is the one its input-dtype scores imply (logsumexp rounded to the input dtype)
    scores = torch.matmul(q, repeat_kv(k, module.num_key_value_groups).transpose(2, 3)) * scale + additive
    lse = torch.logsumexp(scores, -1)
    # the mass eager leaves on the visible keys: the sum of its (input-dtype) probabilities, i.e. its sink scale
    return out, lse, probs.float().sum(-1)


def _sink_flex_lse(module, q, k, v, window, scale):
    """Diagnostic LSE for the lse/scale columns: the blockwise kernel's fp32 LSE on the same inputs. The blockwise
    kernel (the CPU default) uses exactly this LSE; the CUDA flex kernel folds the sink into its own softmax as an
    extra key and exposes no un-sinked LSE, so on CUDA these two columns describe the blockwise kernel."""
    from modeling_sinkmoe.sink_flex import blockwise_attention, to_mask

    with torch.no_grad():
        out, lse = blockwise_attention(q, k, v, to_mask(None, module, q, k, window), scale)
    return out, lse.float()


def _run_sink_flex(q, k, v, sinks, window, prefix, scale):
    from modeling_sinkmoe.sink_flex import sink_flex_attention_forward

    module = _StandIn(sinks, q.shape[1] // k.shape[1], prefix)
    out, _ = sink_flex_attention_forward(module, q, k, v, None, scaling=scale, sliding_window=window, s_aux=sinks)
    _, lse = _sink_flex_lse(module, q, k, v, window, scale)
    return out, lse, torch.sigmoid(lse - sinks.detach().float()[None, :, None])


def _run_flex_attention(q, k, v, sinks, window, prefix, scale):
    """transformers' flex_attention_forward. On CPU with sinks it raises (see the module docstring)."""
    from torch.nn.attention.flex_attention import create_block_mask
    from transformers.integrations.flex_attention import flex_attention_forward

    from modeling_sinkmoe.sink_flex.masks import structure_mask

    module = _StandIn(sinks, q.shape[1] // k.shape[1], prefix)
    if q.device.type == "cpu":  # fail exactly as transformers does, before building a mask
        return flex_attention_forward(module, q, k, v, None, scaling=scale, s_aux=sinks)
    s = q.shape[2]
    block_mask = create_block_mask(structure_mask(window, prefix), None, None, s, s, device=q.device)
    out, lse = flex_attention_forward(module, q, k, v, block_mask, scaling=scale, s_aux=sinks)
    # transformers' own renormalization factor, recomputed from the LSE it returns (already in the model dtype)
    lse = lse.detach()
    sink_col = sinks.detach().view(1, -1, 1).expand_as(lse)
    combined = torch.logsumexp(torch.stack([lse, sink_col], -1), -1)
    return out, lse.float(), torch.exp(lse - combined).float()


def _run_lse_rounded_to_bf16(q, k, v, sinks, window, prefix, scale):
    """Diagnostic: sink_flex's exact fp32 un-sinked output and LSE, sink renormalization with the LSE rounded to bf16.

    Only the rounding differs from sink_flex (renormalization in fp32, output cast to the input dtype), so the
    excess error over sink_flex is what transformers' ``lse.to(value.dtype)`` step alone costs.
    """
    from modeling_sinkmoe.sink_flex import blockwise_attention, to_mask

    module = _StandIn(sinks, q.shape[1] // k.shape[1], prefix)
    out_std, lse = blockwise_attention(q, k, v, to_mask(None, module, q, k, window), scale)
    # .to(bf16) has an identity gradient in autograd, so the gradients also see the rounded forward
    lse = lse.to(torch.bfloat16).float()
    factor = torch.sigmoid(lse - sinks.float()[None, :, None])
    out = (out_std * factor[..., None]).to(q.dtype)
    return out.transpose(1, 2), lse.detach(), factor.detach()


def _run_fp64_rounded(leaves, dout, window, prefix, scale):
    """The reference itself, its output, LSE, scale and gradients rounded to the input dtype: the error floor."""
    dtype = leaves[0].dtype
    ref = [t.detach().double().requires_grad_(True) for t in leaves]
    out, lse, factor = reference_attention(
        *ref, visible_mask(leaves[0].shape[2], window, prefix, leaves[0].device), scale
    )
    out.backward(dout.double().transpose(1, 2))
    for leaf, r in zip(leaves, ref, strict=True):
        leaf.grad = r.grad.to(dtype)
    return out.detach().to(dtype).transpose(1, 2), lse.detach().to(dtype), factor.detach().to(dtype)


_RUNNERS = {
    "eager": _run_eager,
    "sink_flex": _run_sink_flex,
    "flex_attention": _run_flex_attention,
    "lse_rounded_to_bf16": _run_lse_rounded_to_bf16,
}


# ----------------------------------------------------------------------------------------------------------------
# Measurements


def make_inputs(batch, heads, kv_heads, length, head_dim, seed, dtype, device, sink_mean=0.0, sink_std=3.0):
    """q/k/v ~ N(0, 1) in ``dtype`` (scores ~ N(0, 1) after the 1/sqrt(d) scale), sinks ~ N(sink_mean, sink_std) in
    ``dtype`` (gpt-oss keeps sinks in the model dtype), dOut ~ N(0, 1). Same seed, same tensors on every backend."""
    g = torch.Generator().manual_seed(seed)

    def randn(*shape):
        return torch.randn(*shape, generator=g, dtype=torch.float32).to(device=device, dtype=dtype)

    q, k, v = (
        randn(batch, heads, length, head_dim),
        randn(batch, kv_heads, length, head_dim),
        randn(batch, kv_heads, length, head_dim),
    )
    sinks = (torch.randn(heads, generator=g) * sink_std + sink_mean).to(device=device, dtype=dtype)
    dout = randn(batch, length, heads, head_dim)  # in the backends' [B, S, H, D] output layout
    return q, k, v, sinks, dout


def _err(got, ref) -> tuple[float, float]:
    diff = (got.double() - ref).abs()
    return float(diff.max()), float(diff.mean())


def attention_errors(
    backend: str,
    batch: int = 1,
    heads: int = 8,
    kv_heads: int = 2,
    length: int = 256,
    head_dim: int = 64,
    window: int | None = 128,
    prefix: int = 16,
    seed: int = 0,
    device: str = "cpu",
    dtype: str = "bf16",
    sink_mean: float = 0.0,
    sink_std: float = 3.0,
) -> dict:
    """Errors of one attention call of ``backend`` against :func:`reference_attention` (fp64, same rounded inputs).

    Returns ``{"status": "ok" | "unavailable: <reason>" | "error: <reason>", "errors": {quantity: (max, mean)}}``;
    quantities are :data:`QUANTITIES`, missing where the backend does not expose them (eager's LSE is the one its
    dtype-rounded scores imply; its scale is the sum of its probabilities). ``window=None`` is a full layer (then
    ``prefix`` has no effect).
    """
    _check_backend(backend, BACKENDS + DIAGNOSTICS)
    torch_dtype = _check_dtype(dtype)
    for name, value in (
        ("batch", batch),
        ("heads", heads),
        ("kv_heads", kv_heads),
        ("length", length),
        ("head_dim", head_dim),
    ):
        if value <= 0:
            raise ValueError(f"attention_errors: {name} must be > 0, got {value}")
    if heads % kv_heads:
        raise ValueError(f"attention_errors: kv_heads={kv_heads} must divide heads={heads}")
    if window is not None and window <= 0:
        raise ValueError(f"attention_errors: window must be > 0 or None (full attention), got {window}")
    scale = head_dim**-0.5
    q, k, v, sinks, dout = make_inputs(
        batch, heads, kv_heads, length, head_dim, seed, torch_dtype, device, sink_mean, sink_std
    )
    result = {"status": "ok", "errors": {}}

    leaves = [t.detach().clone().requires_grad_(True) for t in (q, k, v, sinks)]
    try:
        if backend == "fp64_rounded":
            out, lse, scale_factor = _run_fp64_rounded(leaves, dout, window, prefix, scale)
        else:
            out, lse, scale_factor = _RUNNERS[backend](*leaves, window, prefix, scale)
            out.backward(dout)
    except (ValueError, RuntimeError, NotImplementedError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        unsupported = backend == "flex_attention" and "cannot be run on CPU" in reason
        result["status"] = f"unavailable: {reason}" if unsupported else f"error: {type(exc).__name__}: {reason}"
        return result

    # the reference sees exactly the rounded inputs the backend saw, so only the backend's arithmetic differs
    ref_leaves = [t.detach().double().requires_grad_(True) for t in (q, k, v, sinks)]
    visible = visible_mask(length, window, prefix, device)
    ref_out, ref_lse, ref_scale = reference_attention(*ref_leaves, visible, scale)
    ref_out.backward(dout.double().transpose(1, 2))
    errors = result["errors"]
    errors["out"] = _err(out.detach().transpose(1, 2), ref_out.detach())
    if lse is not None:
        errors["lse"] = _err(lse.detach(), ref_lse.detach())
    if scale_factor is not None:
        errors["scale"] = _err(scale_factor.detach(), ref_scale.detach())
    for name, leaf, ref in zip(("dq", "dk", "dv", "dsink"), leaves, ref_leaves, strict=True):
        errors[name] = _err(leaf.grad, ref.grad)
    return result


def logprob_agreement(
    preset_model: str,
    backend: str,
    prompt_len: int = 32,
    new_tokens: int = 32,
    seed: int = 0,
    dtype: str = "fp32",
    device: str = "cpu",
    sink_std: float = 1.0,
) -> dict:
    """Logprobs of the same sampled tokens: generation (KV-cache decode) vs one training forward (full sequence).

    The model is ``PRESETS[preset_model]()`` with random init in ``dtype``; its sinks are redrawn from
    N(0, sink_std) so they carry real softmax mass (random init leaves them ~0.02, where they barely matter).
    Sampling is plain multinomial at temperature 1 (no top-k/top-p) for ``new_tokens`` tokens (no early stop).
    Returns ``{"status", "max_abs", "mean_abs", "tokens"}``; differences are of natural-log probabilities.
    On CPU the bf16 difference is exactly 0 for eager and sink_flex (measured): there every row's result is bitwise
    independent of the sequence length (a 37-token forward equals the first 37 rows of a 40-token one), so decode and
    full forward round identically; fp32 differs at ~1e-6 (shape-dependent GEMM blocking). On CUDA expect neither.
    """
    if preset_model not in PRESETS:
        raise ValueError(f"logprob_agreement: unknown preset {preset_model!r}; choose one of {sorted(PRESETS)}")
    _check_backend(backend, BACKENDS)
    torch_dtype = _check_dtype(dtype)
    if prompt_len <= 0 or new_tokens <= 0:
        raise ValueError(f"logprob_agreement: prompt_len and new_tokens must be > 0, got {prompt_len}, {new_tokens}")
    from transformers import AutoModelForCausalLM

    import modeling_sinkmoe  # noqa: F401  (registers sink_flex and the sinkmoe model type)

    result = {"status": "ok", "max_abs": None, "mean_abs": None, "tokens": 0}
    torch.manual_seed(seed)
    config = PRESETS[preset_model]()
    model = AutoModelForCausalLM.from_config(config, attn_implementation=backend, dtype=torch_dtype).to(device).eval()
    with torch.no_grad():
        for module in model.modules():
            if isinstance(getattr(module, "sinks", None), torch.nn.Parameter):
                module.sinks.normal_(0.0, sink_std)
    prompt = torch.randint(0, config.vocab_size, (1, prompt_len), device=device)
    try:
        gen = model.generate(
            prompt,
            attention_mask=torch.ones_like(prompt),
            max_new_tokens=new_tokens,
            min_new_tokens=new_tokens,
            do_sample=True,
            temperature=1.0,
            top_k=0,
            top_p=1.0,
            eos_token_id=None,
            pad_token_id=0,
            output_logits=True,  # raw logits, before any logits processor
            return_dict_in_generate=True,
        )
        sampled = gen.sequences[:, prompt_len:]
        gen_logits = torch.stack(gen.logits, 1).float()
        rollout = gen_logits.log_softmax(-1).gather(-1, sampled[..., None])[..., 0]
        with torch.enable_grad():  # the training forward: grad on, no cache, so the training kernel runs
            logits = model(gen.sequences, attention_mask=torch.ones_like(gen.sequences), use_cache=False).logits
        train = logits.detach().float()[:, prompt_len - 1 : -1].log_softmax(-1).gather(-1, sampled[..., None])[..., 0]
    except (ValueError, RuntimeError, NotImplementedError) as exc:
        reason = str(exc).strip().splitlines()[0]
        unsupported = backend == "flex_attention" and "cannot be run on CPU" in reason
        result["status"] = f"unavailable: {reason}" if unsupported else f"error: {type(exc).__name__}: {reason}"
        return result
    diff = (rollout - train).abs()
    result.update(max_abs=float(diff.max()), mean_abs=float(diff.mean()), tokens=int(diff.numel()))
    return result


# ----------------------------------------------------------------------------------------------------------------
# CLI


@dataclass
class Row:
    section: str  # attention | logprob
    backend: str
    case: str  # attention: full | sliding<w>+prefix<p>; logprob: the preset
    dtype: str
    length: int
    quantity: str  # one of QUANTITIES, or "logprob"
    max_abs: float | None = None
    mean_abs: float | None = None
    status: str = "ok"


def _check_backend(backend, allowed):
    if backend not in allowed:
        raise ValueError(f"unknown backend {backend!r}; choose from {', '.join(allowed)}")


def _check_dtype(dtype):
    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}; choose from {', '.join(DTYPES)}")
    return DTYPES[dtype]


def _parse_window(text: str) -> int | None:
    if text == "full":
        return None
    try:
        window = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"window must be 'full' or a positive integer, got {text!r}") from None
    if window <= 0:
        raise argparse.ArgumentTypeError(f"window must be 'full' or a positive integer, got {window}")
    return window


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.2e}"


def markdown_attention(rows: list[Row]) -> str:
    cols = [("out", 0), ("out", 1), ("lse", 0), ("scale", 0), ("dq", 0), ("dk", 0), ("dv", 0), ("dsink", 0)]
    lines = [
        "| backend | case | length | out max | out mean | lse max | scale max | dq max | dk max | dv max | dsink max |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    keyed: dict[tuple, dict[str, Row]] = {}
    for r in rows:
        keyed.setdefault((r.backend, r.case, r.length, r.dtype), {})[r.quantity] = r
    for (backend, case, length, _), by_q in keyed.items():
        first = next(iter(by_q.values()))
        if first.status != "ok":
            # the full reason is in the JSON/CSV; the table keeps its first sentence
            lines.append(f"| {backend} | {case} | {length} | {first.status.split('. ')[0]} |" + " |" * 7)
            continue
        cells = []
        for q, i in cols:
            r = by_q.get(q)
            cells.append(_fmt(None if r is None else (r.max_abs, r.mean_abs)[i]))
        lines.append(f"| {backend} | {case} | {length} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_logprob(rows: list[Row]) -> str:
    lines = [
        "| preset | backend | dtype | tokens | max abs diff | mean abs diff | status |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        status = r.status.split(". ")[0]
        lines.append(
            f"| {r.case} | {r.backend} | {r.dtype} | {r.length} | {_fmt(r.max_abs)} | {_fmt(r.mean_abs)} | {status} |"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The CLI, validated before the first (possibly minutes-long) measurement."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--backends",
        nargs="+",
        default=list(BACKENDS + DIAGNOSTICS),
        help=f"attention rows: {', '.join(BACKENDS + DIAGNOSTICS)}",
    )
    parser.add_argument("--lengths", nargs="+", type=int, default=[256, 1024])
    parser.add_argument("--dtype", default="bf16", choices=list(DTYPES), help="dtype of the attention inputs")
    parser.add_argument(
        "--windows",
        nargs="+",
        type=_parse_window,
        default=[None, 128],
        help="'full' and/or sliding window sizes (one case each)",
    )
    parser.add_argument("--prefix", type=int, default=16, help="visible prefix of the sliding cases")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument("--kv-heads", type=int, default=2)
    parser.add_argument("--head-dim", type=int, default=64)
    parser.add_argument("--sink-mean", type=float, default=0.0)
    parser.add_argument("--sink-std", type=float, default=3.0)
    parser.add_argument("--presets", nargs="+", default=sorted(PRESETS), help=f"logprob presets: {sorted(PRESETS)}")
    parser.add_argument("--logprob-dtypes", nargs="+", default=["fp32", "bf16"])
    parser.add_argument("--prompt-len", type=int, default=32)
    parser.add_argument("--new-tokens", type=int, default=32)
    parser.add_argument("--skip-logprob", action="store_true", help="only the attention-kernel numerics")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", type=Path, default=Path("outputs/numerics"))
    args = parser.parse_args(argv)

    for backend in args.backends:
        if backend not in BACKENDS + DIAGNOSTICS:
            parser.error(f"unknown backend {backend!r}; choose from {', '.join(BACKENDS + DIAGNOSTICS)}")
    for preset in args.presets:
        if preset not in PRESETS:
            parser.error(f"unknown preset {preset!r}; choose from {', '.join(sorted(PRESETS))}")
    for dtype in args.logprob_dtypes:
        if dtype not in DTYPES:
            parser.error(f"unknown logprob dtype {dtype!r}; choose from {', '.join(DTYPES)}")
    for name in ("batch", "heads", "kv_heads", "head_dim", "prompt_len", "new_tokens"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if any(n <= 0 for n in args.lengths):
        parser.error(f"--lengths must be positive, got {args.lengths}")
    if args.heads % args.kv_heads:
        parser.error(f"--kv-heads {args.kv_heads} must divide --heads {args.heads}")
    if args.prefix < 0:
        parser.error(f"--prefix must be >= 0, got {args.prefix}")
    if args.device not in ("cpu", "cuda") or (args.device == "cuda" and not torch.cuda.is_available()):
        parser.error(
            f"--device {args.device!r} is not available here (cpu{', cuda' if torch.cuda.is_available() else ''})"
        )

    return args


def attention_table(args) -> list[Row]:
    """One row per (window case, length, backend, quantity)."""
    attention_rows: list[Row] = []
    for window in args.windows:
        case = "full" if window is None else f"sliding{window}+prefix{args.prefix}"
        for length in args.lengths:
            for backend in args.backends:
                res = attention_errors(backend, args.batch, args.heads, args.kv_heads, length, args.head_dim, window,
                                       args.prefix, args.seed, args.device, args.dtype, args.sink_mean, args.sink_std)
                if res["status"] != "ok":
                    attention_rows += [
                        Row("attention", backend, case, args.dtype, length, q, status=res["status"]) for q in QUANTITIES
                    ]
                else:
                    attention_rows += [
                        Row("attention", backend, case, args.dtype, length, q, *res["errors"][q])
                        for q in QUANTITIES
                        if q in res["errors"]
                    ]
                print(json.dumps({"case": case, "length": length, "backend": backend, **res}), flush=True)
    return attention_rows


def logprob_table(args) -> list[Row]:
    """One row per (preset, dtype, backend): rollout vs training logprobs of the same sampled tokens."""
    logprob_rows: list[Row] = []
    for preset in args.presets:
        for dtype in args.logprob_dtypes:
            for backend in [b for b in args.backends if b in BACKENDS]:
                res = logprob_agreement(preset, backend, args.prompt_len, args.new_tokens, args.seed, dtype, args.device)
                logprob_rows.append(Row("logprob", backend, preset, dtype, res["tokens"], "logprob",
                                        res["max_abs"], res["mean_abs"], res["status"]))
                print(json.dumps({"preset": preset, "dtype": dtype, "backend": backend, **res}), flush=True)
    return logprob_rows


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    import modeling_sinkmoe  # noqa: F401  (registers sink_flex)

    attention_rows = attention_table(args)
    logprob_rows = [] if args.skip_logprob else logprob_table(args)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [asdict(r) for r in attention_rows + logprob_rows]
    settings = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    report = {"settings": settings, "torch": torch.__version__, "rows": rows}
    (args.out / "numerics.json").write_text(json.dumps(report, indent=2))
    with open(args.out / "numerics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(Row.__dataclass_fields__))
        writer.writeheader()
        writer.writerows(rows)
    print(f"\nAttention numerics ({args.dtype} inputs vs fp64 reference, abs error, device {args.device})\n")
    print(markdown_attention(attention_rows))
    if logprob_rows:
        print("\nRollout (KV-cache decode) vs training forward, |logprob difference| of the same sampled tokens\n")
        print(markdown_logprob(logprob_rows))
    return report


if __name__ == "__main__":
    sys.exit(0 if main() else 1)
