"""Exact blockwise attention with a differentiable log-sum-exp, in plain PyTorch (the CPU kernel and decode path).

Why it exists: on CPU PyTorch refuses FlexAttention's backward and compiled CPU FlexAttention cannot return the LSE,
so training with exact sinks would otherwise mean eager attention and S x S memory. Here queries are cut into row
blocks, each row block visits only the key chunks the mask's block structure allows (a sliding layer costs O(S*w)),
keeps a running max / sum (online softmax) and never holds more than one ``rows x chunk`` score tile. The backward
recomputes the tiles from (q, k, v, out, lse), so saved memory is linear in S. The gradient that reaches the LSE
(through the sink scale) folds into the usual ``D = rowsum(dO * O)`` term: ``dS = P * (dP - (D - dlse))``.

GQA: the G query heads of one KV head are interleaved into the row axis (``[B, Hkv, S*G, D]``), so one matmul
serves the whole group and K/V are never repeated. Tiles are evaluated in fp32 whatever the input dtype.

Left out: dropout, per-head masks, score_mod-style biases other than an additive dense mask.
"""

from __future__ import annotations

import torch
from torch.nn.attention.flex_attention import BlockMask

from . import blocks
from .checkpointing import kept_or_computed
from .masks import SinkFlexMask

__all__ = ["KV_BLOCK", "KV_CHUNK", "Q_BLOCK", "blockwise_attention"]

# Rows (queries) per block, kv positions per planning block, and the largest kv chunk one matmul sees.
# 256 x 1024 fp32 tiles keep the working set a few MB per KV head group; larger chunks mean fewer Python steps.
Q_BLOCK = 256
KV_BLOCK = 128
KV_CHUNK = 1024

_FLOAT_MIN = torch.finfo(torch.float32).min


class _Tiles:
    """Which key chunks each query block visits (:func:`.blocks.plan`), and the mask to apply on each tile."""

    def __init__(self, mask: SinkFlexMask | BlockMask | torch.Tensor, batch_size: int, q_len: int, kv_len: int, device):
        self.mask, self.device = mask, device
        if isinstance(mask, SinkFlexMask):
            self.plan = blocks.plan_for(mask, Q_BLOCK, KV_BLOCK, KV_CHUNK)
            if "blockwise_mods" not in mask.cache:  # built once per mask, i.e. once per layer type and forward
                batched = mask.padding is not None or mask.extra is not None
                b = torch.arange(batch_size if batched else 1, device=device)[:, None, None]
                h = torch.zeros((), dtype=torch.long, device=device)
                mask.cache["blockwise_mods"] = {False: mask.mask_mod, True: mask.tile_mod}, b, h
            self.mods, self.b, self.h = mask.cache["blockwise_mods"]
        elif isinstance(mask, BlockMask):
            # its block structure (union over batch) picks the tiles; mask_mod masks the partial ones and, as in
            # flex, tiles that are full in every sequence skip it
            any_vis, all_vis = blocks.block_mask_structure(mask)
            if any_vis.shape[1] != 1:
                raise ValueError("sink_flex: per-head BlockMasks are not supported by the blockwise kernel")
            q_block, kv_block = mask.BLOCK_SIZE
            self.plan = blocks.plan(any_vis.any(0)[0].cpu(), all_vis.all(0)[0].cpu(), q_block, kv_block, q_len,
                                    kv_len, KV_CHUNK)
            self.mods = {False: mask.mask_mod, True: None}
            # flex calls mask_mod with the real batch index even when the tables broadcast over the batch
            self.b = torch.arange(batch_size, device=device)[:, None, None]
            self.h = torch.zeros((), dtype=torch.long, device=device)
            self.mask = None
        else:  # dense [B|1, 1, q, kv] tensor: no sparsity, the tensor is the mask
            if mask.dim() != 4 or mask.shape[1] != 1:
                raise ValueError(
                    f"sink_flex: a dense attention mask must be [batch, 1, q, kv], got {tuple(mask.shape)}"
                )
            chunks = [(k, min(k + KV_CHUNK, kv_len), False) for k in range(0, kv_len, KV_CHUNK)]
            self.plan = [(q, min(q + Q_BLOCK, q_len), chunks) for q in range(0, q_len, Q_BLOCK)]

    def apply(self, scores: torch.Tensor, q0: int, q1: int, k0: int, k1: int, full: bool, groups: int) -> None:
        """Masks ``scores`` ([B, Hkv, (q1-q0)*G, k1-k0], rows interleaved by group) in place."""
        if isinstance(self.mask, torch.Tensor):  # dense mask
            tile = self.mask[:, 0, q0:q1, k0:k1]
            view = scores.unflatten(2, (q1 - q0, groups))
            if tile.dtype == torch.bool:
                view.masked_fill_(~tile[:, None, :, None, :], float("-inf"))
            else:  # additive mask, as eager adds it
                view.add_(tile[:, None, :, None, :].to(scores.dtype))
            return
        mod = self.mods[full]
        if mod is None:
            return
        qi = torch.arange(q0, q1, device=self.device)[None, :, None]
        ki = torch.arange(k0, k1, device=self.device)[None, None, :]
        visible = torch.broadcast_to(mod(self.b, self.h, qi, ki), (-1, q1 - q0, k1 - k0))
        scores.unflatten(2, (q1 - q0, groups)).masked_fill_(~visible[:, None, :, None, :], float("-inf"))


def _forward(q, k, v, tiles: _Tiles, groups: int):
    """q [B, Hkv, S*G, D] pre-scaled fp32, k/v [B, Hkv, Skv, D] fp32 -> out [B, Hkv, S*G, Dv], lse [B, Hkv, S*G]."""
    out = lse = None
    if len(tiles.plan) != 1:
        out = q.new_zeros(*q.shape[:-1], v.shape[-1])
        lse = q.new_full(q.shape[:-1], float("-inf"))
    for q0, q1, chunks in tiles.plan:
        rows = slice(q0 * groups, q1 * groups)
        qb = q[:, :, rows]
        m = acc = denom = None  # running max (may be -inf), numerator, denominator
        for k0, k1, full in chunks:
            s = torch.matmul(qb, k[:, :, k0:k1].transpose(-1, -2))
            tiles.apply(s, q0, q1, k0, k1, full, groups)
            m_new = s.amax(-1, keepdim=True)
            if m is not None:
                m_new = torch.maximum(m, m_new)
            m_safe = m_new.clamp_min(_FLOAT_MIN)  # finite even on rows with nothing visible yet
            p = s.sub_(m_safe).exp_()
            if m is None:
                denom, acc = p.sum(-1, keepdim=True), torch.matmul(p, v[:, :, k0:k1])
            else:
                corr = (m - m_safe).exp_()  # exp(-inf) = 0 where nothing was visible before
                denom = denom.mul_(corr).add_(p.sum(-1, keepdim=True))
                acc = acc.mul_(corr).add_(torch.matmul(p, v[:, :, k0:k1]))
            m = m_new
        if m is None:
            if out is None:  # a single block with nothing visible
                return q.new_zeros(*q.shape[:-1], v.shape[-1]), q.new_full(q.shape[:-1], float("-inf"))
            continue
        # denom >= 1 wherever a key is visible (the max term is exp(0)); 0 on fully masked rows, where acc = 0
        block_out, block_lse = acc / denom.clamp_min(1.0), (m_safe + denom.log()).squeeze(-1)
        if out is None:
            return block_out, block_lse
        out[:, :, rows], lse[:, :, rows] = block_out, block_lse
    return out, lse


def _backward(q, k, v, out, lse, dout, dlse, tiles: _Tiles, groups: int):
    delta = (dout * out).sum(-1)
    if dlse is not None:
        delta = delta - dlse
    lse = lse.masked_fill(lse == float("-inf"), 0.0)  # fully masked rows: every score is -inf, P = 0
    dq, dk, dv = torch.zeros_like(q), torch.zeros_like(k), torch.zeros_like(v)
    for q0, q1, chunks in tiles.plan:
        rows = slice(q0 * groups, q1 * groups)
        qb, dob = q[:, :, rows], dout[:, :, rows]
        lb, db = lse[:, :, rows, None], delta[:, :, rows, None]
        for k0, k1, full in chunks:
            kc, vc = k[:, :, k0:k1], v[:, :, k0:k1]
            s = torch.matmul(qb, kc.transpose(-1, -2))
            tiles.apply(s, q0, q1, k0, k1, full, groups)
            p = s.sub_(lb).exp_()
            dv[:, :, k0:k1] += torch.matmul(p.transpose(-1, -2), dob)
            ds = torch.matmul(dob, vc.transpose(-1, -2)).sub_(db).mul_(p)
            dq[:, :, rows] += torch.matmul(ds, kc)
            dk[:, :, k0:k1] += torch.matmul(ds.transpose(-1, -2), qb)
    return dq, dk, dv


class _BlockwiseAttention(torch.autograd.Function):
    @staticmethod
    def forward(ctx, q, k, v, tiles, groups):
        out, lse = kept_or_computed(lambda: _forward(q, k, v, tiles, groups))
        ctx.save_for_backward(q, k, v, out, lse)
        ctx.tiles, ctx.groups = tiles, groups
        return out, lse

    @staticmethod
    def backward(ctx, dout, dlse):
        q, k, v, out, lse = ctx.saved_tensors
        if dout is None:
            dout = torch.zeros_like(out)
        with torch.autocast(q.device.type, enabled=False):  # fp32 tiles by design, also under mixed precision
            dq, dk, dv = _backward(q, k, v, out, lse, dout.float().contiguous(), dlse, ctx.tiles, ctx.groups)
        return dq, dk, dv, None, None


def blockwise_attention(
    query: torch.Tensor,
    key: torch.Tensor,
    value: torch.Tensor,
    mask: SinkFlexMask | BlockMask | torch.Tensor,
    scale: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact masked attention. query [B, H, Sq, D], key/value [B, Hkv, Skv, D(v)], H a multiple of Hkv.

    Returns ``(out [B, H, Sq, Dv] fp32, lse [B, H, Sq] fp32)``, both differentiable; fully masked rows give
    out = 0 and lse = -inf.
    """
    with torch.autocast(query.device.type, enabled=False):  # fp32 tiles by design, also under mixed precision
        return _blockwise_attention(query, key, value, mask, scale)


def _blockwise_attention(query, key, value, mask, scale):
    b, h, sq, _ = query.shape
    hkv, skv = key.shape[1], key.shape[2]
    groups = h // hkv
    # [B, H, Sq, D] -> [B, Hkv, Sq*G, D]: row s*G + g is query s of group member g (one copy, fused with upcast)
    q = (query.float() * scale).unflatten(1, (hkv, groups)).transpose(2, 3).reshape(b, hkv, sq * groups, -1)
    # A head whose [Skv, D] block is dense (a KV cache's view of its buffer) is read in place: copying the cache
    # was most of a decode step. Other layouts (e.g. transposed projections) are made contiguous once.
    k, v = (t.float() if t.stride(-1) == 1 and t.stride(-2) == t.shape[-1] else t.float().contiguous()
            for t in (key, value))
    tiles = _Tiles(mask, b, sq, skv, query.device)
    if torch.is_grad_enabled() and (query.requires_grad or key.requires_grad or value.requires_grad):
        out, lse = _BlockwiseAttention.apply(q, k, v, tiles, groups)
    else:
        out, lse = _forward(q, k, v, tiles, groups)
    out = out.unflatten(2, (sq, groups)).transpose(2, 3).reshape(b, h, sq, -1)
    lse = lse.unflatten(2, (sq, groups)).transpose(2, 3).reshape(b, h, sq)
    return out, lse
