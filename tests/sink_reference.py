"""Independent dense fp64 oracle for sink attention (like gpt-oss's reference ``sdpa``), shared by sink_flex tests."""

import torch


def reference_visible(q_len, kv_len, q_offset=0, kv_offset=0, window=None, prefix=0, padding=None):
    """[B|1, 1, q, kv] bool: causal AND (window OR key < prefix) AND padding, absolute positions, eager's window."""
    qa = torch.arange(q_len)[:, None] + q_offset
    ka = torch.arange(kv_len)[None, :] + kv_offset
    visible = ka <= qa
    if window is not None:
        visible = visible & ((ka > qa - window) | (ka < prefix))
    visible = visible[None, None]
    if padding is not None:
        visible = visible & padding[:, None, None, :].bool()
    return visible


def reference_attention(q, k, v, visible, sinks=None, scale=None):
    """q [B, H, Sq, D], k/v [B, Hkv, Skv, D], visible broadcastable to [B, H, Sq, Skv] -> fp64 [B, H, Sq, Dv].

    A zero-value sink logit per head joins the softmax and is dropped; rows with nothing visible give zeros.
    """
    q, k, v = q.double(), k.double(), v.double()
    groups = q.shape[1] // k.shape[1]
    k, v = k.repeat_interleave(groups, 1), v.repeat_interleave(groups, 1)
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    scores = (q @ k.transpose(-1, -2) * scale).masked_fill(~visible, float("-inf"))
    if sinks is None:
        sink = torch.full((q.shape[1],), float("-inf"), dtype=torch.float64, device=q.device)
    else:
        sink = sinks.double()
    scores = torch.cat([scores, sink[None, :, None, None].expand(*scores.shape[:-1], 1)], dim=-1)
    peak = scores.amax(-1, keepdim=True)
    probs = (scores - peak.masked_fill(peak == float("-inf"), 0)).exp()
    probs = probs / probs.sum(-1, keepdim=True).clamp_min(1e-300)
    return probs[..., :-1] @ v


def reference_tree_visible(length, position, paths, window=None, prefix=0):
    """[L, L] bool for sequences laid out in one row (a prefix tree): q sees kv iff some sequence has both on its
    path (``paths``: sequence -> row index of each of its tokens), kv no later, within the window by position (or
    kv in the prefix). Built from the sequences themselves, not from a mask's ``reach``."""
    visible = torch.zeros(length, length, dtype=torch.bool)
    for path in paths.values():
        for i, q in enumerate(path.tolist()):
            for kv in path[: i + 1].tolist():
                near = window is None or position[q] - position[kv] < window or position[kv] < prefix
                visible[q, kv] |= bool(near)
    return visible
