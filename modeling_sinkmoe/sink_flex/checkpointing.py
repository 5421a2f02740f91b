"""Activation checkpointing that keeps attention's results: ``keep_attention``, a ``context_fn`` for torch's
non-reentrant checkpoint.

Under checkpointing each layer's forward runs twice: for the loss, and again in the backward to rebuild what it
saved. On CPU, attention is most of a long row's layer time, while its results (output and lse, linear in S) are
small beside what the checkpoint drops. So the sink_flex kernels record them in the first forward and hand them
back in the recompute instead of computing them again. The recompute still saves the same tensors in the same
order, so the backward is the one it would have been.

torch's selective checkpointing (``create_selective_checkpoint_contexts``) does the same for registered ops, but
these kernels are autograd Functions over Python loops, which it does not see.

    model.gradient_checkpointing_enable({"use_reentrant": False, "context_fn": sink_flex.keep_attention})
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable

__all__ = ["keep_attention", "kept_or_computed"]

_current = threading.local()  # the checkpoint phase a kernel call runs in, if any


class _Phase:
    """The forward (``replay`` False: record) or the recompute (True: hand back) of one checkpointed call."""

    def __init__(self, kept: collections.deque, replay: bool):
        self.kept, self.replay = kept, replay

    def __enter__(self):
        self.outer = getattr(_current, "phase", None)
        _current.phase = self
        return self

    def __exit__(self, *exc):
        _current.phase = self.outer


class _KeepAttention(str):
    """The ``context_fn``. A str (its own name) so that training arguments holding it stay JSON-serializable, as
    transformers' TensorBoard callback needs."""

    def __call__(self):
        kept = collections.deque()
        return _Phase(kept, replay=False), _Phase(kept, replay=True)


keep_attention = _KeepAttention("sink_flex.keep_attention")


def kept_or_computed(compute: Callable[[], tuple]) -> tuple:
    """``compute()``'s tensors; inside a checkpoint with ``keep_attention``, recorded in its forward and handed back,
    not recomputed, in its recompute (in call order, which the recompute repeats)."""
    phase = getattr(_current, "phase", None)
    if phase is None:
        return compute()
    if phase.replay and phase.kept:
        return phase.kept.popleft()
    result = compute()
    if not phase.replay:
        phase.kept.append(tuple(None if t is None else t.detach() for t in result))
    return result
