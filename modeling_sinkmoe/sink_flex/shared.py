"""Batched decode over rows that share their first keys: :class:`SharedPrefix` says which rows hold copies of the
same keys, and :func:`shared_prefix` makes it known to the attention calls of a ``generate``.

Why: a group of rollouts starts from one prompt, and a left-padded batch cache holds one copy of that prompt's keys
per row. Decode is bandwidth-bound on CPU, so reading the copy once for the whole group (its queries stacked as one
row, :func:`.sdpa.flash_shared_prefix`) instead of once per row is most of a step's attention saved. The layout is
the caller's knowledge (it copied the keys), which a model's attention call cannot see, hence a context, as
``torch.nn.attention.sdpa_kernel`` is one. Left out: prefixes shared by some rows of another group (no nesting).
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass, field

import torch

from .masks import all_true

__all__ = ["SharedPrefix", "current_shared_prefix", "shared_prefix"]

_current = threading.local()


@dataclass(frozen=True)
class SharedPrefix:
    """Key layout of a batched decode (``B`` rows, keys left-padded, new keys appended at the end).

    ``groups``: per group, ``(rows, source, k0, k1)``: the rows whose first ``k1 - k0`` real keys and values are the
    same, bit for bit, in every layer, and the key span ``[k0, k1)`` of row ``source`` (one of them) that is read for
    all. ``own_start[b]``: the first key of row ``b`` after its shared span (its first real key if it is in no group);
    row ``b``'s copy of its group's span ends there. Only full-attention layers use it: every query of a row sees its
    whole shared span, so every copy must be real keys (:meth:`check_real`, at the layout's first call: build one
    layout per batch cache).
    """

    groups: tuple[tuple[torch.Tensor, int, int, int], ...]
    own_start: torch.Tensor  # [B] long
    _checked: list = field(default_factory=list, init=False, repr=False, compare=False)  # see check_real

    def __post_init__(self):
        batch, seen = self.own_start.shape[0], set()
        for rows, source, k0, k1 in self.groups:
            members = rows.tolist()
            if not 0 <= k0 < k1 or source not in members or seen & set(members) or not all(0 <= r < batch
                                                                                        for r in members):
                raise ValueError(f"SharedPrefix: bad group (rows {members}, source {source}, keys [{k0}, {k1})) for "
                                 f"a batch of {batch} rows (spans must be non-empty, rows disjoint and in the batch, "
                                 "the source one of the rows)")
            if int(self.own_start[source]) != k1 or bool((self.own_start[rows] < k1 - k0).any()):
                raise ValueError(f"SharedPrefix: own_start of the rows {members} must end their copy of keys "
                                 f"[{k0}, {k1}) (the source's at {k1})")
            seen |= set(members)

    def check_real(self, padding: torch.Tensor | None) -> None:
        """Raise unless every row's copy of its group's span is real keys in ``padding`` (``[B, keys]``, True where
        real). Checked at the first call only: the steps of one ``generate`` share those keys, and a check of 16
        rows x 8K keys cost 3% of a decode step."""
        if self._checked or padding is None:
            return
        for rows, _, k0, k1 in self.groups:
            for row, end in zip(rows.tolist(), self.own_start[rows].tolist(), strict=True):
                if not all_true(padding[row, end - (k1 - k0) : end]):
                    raise ValueError(f"SharedPrefix: row {row}'s copy of its group's shared keys [{end - (k1 - k0)}, "
                                     f"{end}) holds padding; a group's shared keys must all be real")
        self._checked.append(True)

    @property
    def batch_size(self) -> int:
        return self.own_start.shape[0]

    @functools.cached_property
    def group_rows(self) -> list[slice | torch.Tensor]:
        """Each group's rows as an index: a slice where they are consecutive (rollout groups are), so that a decode
        step indexes them with views instead of gathers."""
        return [_as_slice(rows) for rows, *_ in self.groups]

    @functools.cached_property
    def own_key_buckets(self) -> list[torch.Tensor | None]:
        """Rows whose own keys one attention call covers: all (None) when every row is in a group, else the rows in
        groups and the rest (a row in no group would otherwise widen every row's span to its first real key)."""
        grouped = torch.zeros(self.batch_size, dtype=torch.bool)
        for rows, *_ in self.groups:
            grouped[rows.cpu()] = True
        if bool(grouped.all()):
            return [None]
        return [rows.to(self.own_start.device) for rows in (grouped.nonzero()[:, 0], (~grouped).nonzero()[:, 0])
                if rows.numel()]


def _as_slice(rows: torch.Tensor) -> slice | torch.Tensor:
    first, n = int(rows[0]), rows.shape[0]
    consecutive = bool((rows == torch.arange(first, first + n, device=rows.device)).all())
    return slice(first, first + n) if consecutive else rows


class shared_prefix:  # noqa: N801  (a context manager used like a function, as torch's sdpa_kernel)
    """Inside, batched decode steps of ``layout.batch_size`` rows read each group's shared keys once (CPU, fp32,
    kernel choice ``auto``; other calls are unchanged). ``None`` is allowed and changes nothing. Re-entrant, so one
    object may serve many ``with`` blocks."""

    def __init__(self, layout: SharedPrefix | None):
        self.layout, self._outer = layout, []

    def __enter__(self) -> SharedPrefix | None:
        self._outer.append(getattr(_current, "layout", None))
        _current.layout = self.layout
        return self.layout

    def __exit__(self, *exc) -> None:
        _current.layout = self._outer.pop()


def current_shared_prefix() -> SharedPrefix | None:
    return getattr(_current, "layout", None)
