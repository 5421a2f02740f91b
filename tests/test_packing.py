"""Packed (padding-free) GRPO updates, `trainer/packing.py`: the row planner, and exactness against TRL's own padded
forward on the same trainer, weights and batch.

The batch: 2 groups x 2 scripted multi-turn episodes of unequal lengths (15 to 55 tokens, 1 to 3 sampled turns with
observations between them), fed to the real `MultiTurnGRPOTrainer` through its rollout worker; TRL builds the
padded batch, the old logprobs (`num_iterations=2`), the reference logprobs (`beta > 0`) and the loss. The model:
the tiny SinkMoe with weights large enough that attention and sinks move the logits, sliding window 8 (episodes
are longer), a visible prefix of 4 keys on sliding layers, blockwise tiles of 16 x 8 keys so rows span many tiles.
Checked within 1e-5 (fp32): old, reference and current per-token logprobs, entropies, the loss, every parameter's
gradient, and the MoE load-balancing loss; with the default budget (long episodes alone, short ones together),
a budget that puts three episodes in one row, activation checkpointing and temperature 0.7.

A visible prefix under left padding: it is each row's first real tokens, so the padded batch, the packed rows and
each episode alone (TRL's forward on a batch of one, what the rollout saw) agree.
"""

import copy
import logging

import gymnasium as gym
import pytest
import torch
from datasets import Dataset
from transformers import AutoModelForCausalLM, AutoTokenizer, masking_utils
from trl import GRPOTrainer

from modeling_sinkmoe.sink_flex import blockwise, prefix_tree_block_mask, real_spans
from trainer import Episode, MultiTurnGRPOConfig, MultiTurnGRPOTrainer, packing
from trainer.packing import UpdatePacker, plan_rows

TOL = 1e-5
PROMPTS_EQUAL = (12, 12, 12, 12)
PROMPTS_UNEQUAL = (12, 7, 20, 3)
TURNS = ([(5, 9), (7, 0)], [(3, 0)], [(6, 11), (4, 13), (9, 0)], [(8, 6), (2, 0)])  # (sampled, observation)
REWARDS = (1.0, 0.0, 0.5, 0.0)


def test_plan_rows_first_fit_decreasing():
    lengths = [5, 3, 8, 2, 0, 4]
    rows = plan_rows(lengths, 8)
    assert rows == [[2], [0, 1], [5, 3]]  # longest first, each into the first row with room; the empty one left out
    assert sorted(i for r in rows for i in r) == [0, 1, 2, 3, 5]
    assert all(sum(lengths[i] for i in r) <= 8 for r in rows)
    assert plan_rows(lengths, 100) == [[2, 0, 5, 1, 3]]
    assert plan_rows([3, 3, 3], 3) == [[0], [1], [2]]


def test_plan_rows_oversized_episode_gets_its_own_row():
    assert plan_rows([10, 3, 2], 8) == [[0], [1, 2]]  # nothing joins the 10-token episode
    with pytest.raises(ValueError, match="budget must be >= 1"):
        plan_rows([3], 0)
    with pytest.raises(ValueError, match="max_packed_tokens must be >= 1"):
        UpdatePacker(0)
    with pytest.raises(ValueError, match="max_packed_tokens must be >= 1"):
        MultiTurnGRPOConfig(output_dir="x", max_packed_tokens=0, use_cpu=True, report_to=[])


def test_real_spans():
    mask = torch.tensor([[0, 0, 1, 1, 1, 0], [1, 1, 1, 1, 1, 1], [0, 0, 0, 0, 0, 0]])
    assert real_spans(mask) == ([2, 0, 0], [3, 6, 0])
    assert real_spans(torch.tensor([[1, 0, 1]])) is None  # a hole


def _randomize(model, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if "norm" not in name:
                std = 1.0 if name.endswith("sinks") else 0.15 if p.dim() >= 2 else 0.05
                p.copy_(torch.randn(p.shape, generator=g) * std)
    return model


@pytest.fixture(scope="module")
def checkpoints(tiny_checkpoint, tmp_path_factory):
    """Tiny SinkMoe checkpoints (window 8), randomized, with and without a visible prefix of 4."""
    base, built = tiny_checkpoint(), {}
    for prefix in (0, 4):
        path = tmp_path_factory.mktemp(f"packing_prefix{prefix}")
        model = AutoModelForCausalLM.from_pretrained(base, visible_prefix_length=prefix, sliding_window=8)
        _randomize(model).save_pretrained(path)
        AutoTokenizer.from_pretrained(base).save_pretrained(path)
        built[prefix] = path
    return built


class _Env(gym.Env):
    def reset(self, *, seed=None, options=None):
        return [{"role": "user", "content": "x"}], {}

    def step(self, action):
        return [], 0.0, True, False, {}


def _episodes(prompt_lengths) -> list[Episode]:
    g = torch.Generator().manual_seed(0)
    ids = lambda n: torch.randint(5, 1000, (n,), generator=g).tolist()  # noqa: E731
    episodes = []
    for prompt, turns, reward in zip(prompt_lengths, TURNS, REWARDS, strict=True):
        e = Episode(row={"task_id": "t"}, prompt_ids=ids(prompt))
        for sampled, observation in turns:
            e.add_sampled(ids(sampled), None)
            if observation:
                e.add_context(ids(observation))
        e.finish("complete", reward)
        episodes.append(e)
    return episodes


def _trainer(path, tmp_path, attn="sink_flex", **overrides):
    args = MultiTurnGRPOConfig(**{
        "output_dir": str(tmp_path), "per_device_train_batch_size": 4, "num_generations": 2, "num_iterations": 2,
        "beta": 0.1, "max_new_tokens_per_turn": 8, "max_episode_tokens": 256, "report_to": [], "use_cpu": True,
        "save_strategy": "no", "activation_checkpointing": False, "disable_tqdm": True, "log_episodes_steps": 0,
        **overrides})
    model = AutoModelForCausalLM.from_pretrained(path, attn_implementation=attn)
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=_Env, processing_class=AutoTokenizer.from_pretrained(path),
                                   train_dataset=Dataset.from_dict({"task_id": ["a", "b"]}))
    trainer.model.train()
    trainer.current_gradient_accumulation_steps = 1  # set by the training loop, read by the dapo normalizer
    return trainer


def _update(trainer, episodes, packer):
    """One update as `train()` runs it: TRL's batch (old and reference logprobs included), loss, backward."""
    trainer.update_packer = packer
    trainer.rollout_worker.run = lambda rows: copy.deepcopy(episodes)
    trainer.model.zero_grad()
    inputs = trainer._generate_and_score_completions([{"task_id": "a"}] * 2 + [{"task_id": "b"}] * 2)
    loss = trainer.compute_loss(trainer.model, inputs)
    loss.backward()
    ids = torch.cat([inputs["prompt_ids"], inputs["completion_ids"]], 1)
    mask = torch.cat([inputs["prompt_mask"], inputs["completion_mask"]], 1)
    logps, entropies, aux = trainer._get_per_token_logps_and_entropies(
        trainer.model, ids, mask, inputs["completion_ids"].shape[1], compute_entropy=True,
        compute_aux_loss=trainer.aux_loss_enabled)
    grads = {n: p.grad.clone() for n, p in trainer.model.named_parameters() if p.grad is not None}
    return {"inputs": inputs, "loss": loss.detach(), "logps": logps.detach(), "entropies": entropies.detach(),
            "aux": None if aux is None else aux.detach(), "grads": grads}


def _small_tiles(monkeypatch):
    monkeypatch.setattr(blockwise, "Q_BLOCK", 16)
    monkeypatch.setattr(blockwise, "KV_BLOCK", 8)
    monkeypatch.setattr(blockwise, "KV_CHUNK", 16)


def _max_diff(a, b):
    return (a - b).abs().max().item()


CASES = {
    # name: (prefix, attention, prompt lengths, packer budget, config overrides)
    "sink_flex-prefix": (4, "sink_flex", PROMPTS_EQUAL, None, {}),
    "sink_flex-prefix-3-per-row-ckpt-temp-aux": (
        4, "sink_flex", PROMPTS_EQUAL, 120,
        {"activation_checkpointing": True, "temperature": 0.7, "router_aux_loss_coef": 0.01}),
    "sink_flex-left-padded": (0, "sink_flex", PROMPTS_UNEQUAL, 64, {}),
    "sink_flex-prefix-left-padded": (4, "sink_flex", PROMPTS_UNEQUAL, 64, {}),
    "eager-prefix": (4, "eager", PROMPTS_EQUAL, 120, {}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_packed_update_equals_padded(case, checkpoints, tmp_path, monkeypatch):
    prefix, attn, prompts, budget, overrides = CASES[case]
    _small_tiles(monkeypatch)
    trainer = _trainer(checkpoints[prefix], tmp_path, attn, **overrides)
    episodes = _episodes(prompts)
    padded = _update(trainer, episodes, None)
    packed = _update(trainer, episodes, UpdatePacker(budget))
    rows = trainer.update_packer.last_rows
    assert any(len(r) > 1 for r in rows) and len(rows) < len(episodes)  # documents really share rows
    if budget:
        assert max(len(r) for r in rows) == 3
    assert list(trainer.update_packer.probed.values()) == [True, True]  # policy and reference model probed
    assert padded["inputs"]["completion_mask"].float().mean() < 0.7  # the padded batch is mostly padding
    _assert_same_update(packed, padded, overrides)


def _assert_same_update(packed, padded, overrides):
    for key in ("old_per_token_logps", "ref_per_token_logps"):
        assert _max_diff(packed["inputs"][key], padded["inputs"][key]) < TOL, key
    assert _max_diff(packed["logps"], padded["logps"]) < TOL
    assert _max_diff(packed["entropies"], padded["entropies"]) < TOL
    assert abs(packed["loss"].item() - padded["loss"].item()) < TOL
    assert packed["grads"].keys() == padded["grads"].keys() and len(padded["grads"]) >= 30
    for name, grad in padded["grads"].items():
        assert _max_diff(packed["grads"][name], grad) < TOL, name
    assert max(padded["grads"][n].abs().max() for n in padded["grads"] if n.endswith("sinks")) > 1e-3
    if overrides.get("router_aux_loss_coef"):
        assert padded["aux"] is not None and abs(packed["aux"].item() - padded["aux"].item()) < TOL


def _shared_episodes() -> list[Episode]:
    """Two groups whose prompts share 6 leading tokens; in group a the episodes share their first reply, in group b
    episode 3 is a prefix of episode 2 (it ended where 2 went on): a prefix tree three levels deep."""
    g = torch.Generator().manual_seed(1)
    ids = lambda n: torch.randint(5, 1000, (n,), generator=g).tolist()  # noqa: E731
    system, prompt_a, prompt_b, reply = ids(6), ids(6), ids(6), ids(5)
    specs = [(prompt_a, [reply, ids(9), ids(7)], 1.0), (prompt_a, [reply, ids(4), ids(11), ids(3)], 0.0),
             (prompt_b, [ids(6), ids(10), ids(8)], 0.5), (prompt_b, None, 0.0)]
    episodes = []
    for prompt, parts, reward in specs:
        e = Episode(row={"task_id": "t"}, prompt_ids=system + prompt)
        parts = parts or [episodes[2].completion_ids[:6]]
        for k, part in enumerate(parts):
            (e.add_sampled(part, None) if k % 2 == 0 else e.add_context(part))
        e.finish("complete", reward)
        episodes.append(e)
    assert episodes[2].token_ids[: len(episodes[3].token_ids)] == episodes[3].token_ids
    return episodes


@pytest.mark.parametrize("budget, overrides", [
    (None, {"router_aux_loss_coef": 0.01}),
    (40, {"activation_checkpointing": True, "temperature": 0.7}),
], ids=["one-tree-aux", "split-trees-ckpt-temp"])
def test_shared_prefixes_computed_once_equal_padded(budget, overrides, checkpoints, tmp_path, monkeypatch):
    """Shared prompts and replies are computed once (prefix-tree rows), and the update is still TRL's padded one:
    logprobs, entropies, old/reference logprobs, loss, every gradient, the load-balancing loss (tokens weighted by
    the episodes through them)."""
    _small_tiles(monkeypatch)
    trainer = _trainer(checkpoints[4], tmp_path, **overrides)
    episodes = _shared_episodes()
    padded = _update(trainer, episodes, None)
    packed = _update(trainer, episodes, UpdatePacker(budget))
    lengths = [len(e.token_ids) for e in episodes]
    if budget is None:
        assert trainer.update_packer.last_rows == [[0, 1, 3, 2]]  # one tree (depth-first order), one row
    else:
        assert len(trainer.update_packer.last_rows) >= 2
    seqs = [torch.tensor(e.token_ids) for e in episodes]
    units, _ = packing.make_units(seqs, share=True)
    # the system prompt once instead of 4x, group a's prompt + reply once instead of 2x, episode 3 inside episode 2;
    # two nodes with two children each: their last token twice
    assert len(units) == 1 and len(units[0]) == sum(lengths) - 6 * 3 - (6 + 5) - (6 + 6) + 2
    _assert_same_update(packed, padded, overrides)


def test_episodes_longer_than_the_budget_get_rows_of_their_own(checkpoints, tmp_path, caplog):
    trainer = _trainer(checkpoints[4], tmp_path, num_iterations=1, beta=0.0)
    episodes = _episodes(PROMPTS_EQUAL)  # 33, 15, 55 and 28 tokens
    padded = _update(trainer, episodes, None)
    with caplog.at_level(logging.WARNING, logger="trainer.packing"):
        packed = _update(trainer, episodes, UpdatePacker(30))
    assert trainer.update_packer.last_rows == [[2], [0], [3], [1]]  # 15 + 28 > 30: nothing shares a row either
    assert [r.message for r in caplog.records] == [
        "pack_updates: an episode of 55 tokens exceeds max_packed_tokens=30; each such episode gets a row of its own"]
    assert _max_diff(packed["logps"], padded["logps"]) < TOL


def test_left_padded_prefix_equals_each_episode_alone(checkpoints, tmp_path, monkeypatch):
    """With a visible prefix and unequal prompts, packed rows and TRL's left-padded batch both give each episode
    what it gets alone (no padding), as the rollout scored it: pad slots do not use up the prefix."""
    _small_tiles(monkeypatch)
    trainer = _trainer(checkpoints[4], tmp_path)
    episodes = _episodes(PROMPTS_UNEQUAL)
    packed = _update(trainer, episodes, UpdatePacker(64))
    inputs, logps = packed["inputs"], packed["logps"]
    trainer.update_packer = None
    for i, e in enumerate(episodes):
        ids = torch.tensor([e.token_ids])
        with torch.no_grad():
            alone, _, _ = trainer._get_per_token_logps_and_entropies(
                trainer.model, ids, torch.ones_like(ids), len(e.completion_ids))
        n = len(e.completion_ids)
        assert torch.equal(inputs["completion_ids"][i, :n], ids[0, -n:])
        assert _max_diff(logps[i, :n], alone[0]) < TOL
        assert (logps[i, n:] == 0).all()
    padded = _update(trainer, episodes, None)["logps"]
    assert _max_diff(padded, logps) < TOL


def _crossing_tree_mask(position, reach, window, prefix, block=128):
    return prefix_tree_block_mask(position, torch.full_like(reach, reach.shape[0]), window, prefix, block)


@pytest.mark.parametrize("attn", ["eager", "sink_flex"])
def test_probe_failure_falls_back_to_padded(attn, checkpoints, tmp_path, monkeypatch, caplog):
    """A model whose mask would ignore the documents fails the probe; the update is TRL's padded one, with one log
    line. Broken here: transformers' packed detection (eager: documents from position ids), the prefix-tree mask
    (sink_flex: every key reaches the end of the row)."""
    monkeypatch.setattr(masking_utils, "find_packed_sequence_indices", lambda position_ids: None)
    monkeypatch.setattr(packing, "prefix_tree_block_mask", _crossing_tree_mask)
    trainer = _trainer(checkpoints[0], tmp_path, attn, num_iterations=1, beta=0.0)
    episodes = _episodes(PROMPTS_UNEQUAL)
    padded = _update(trainer, episodes, None)
    with caplog.at_level(logging.WARNING, logger="trainer.packing"):
        packed = _update(trainer, episodes, UpdatePacker())
        _update(trainer, episodes, trainer.update_packer)
    assert list(trainer.update_packer.probed.values()) == [False]
    assert trainer.update_packer.last_rows == []
    assert [r.message for r in caplog.records].count(caplog.records[0].message) == 1
    assert "attention crossed documents" in caplog.records[0].message
    assert torch.equal(packed["logps"], padded["logps"])


def test_unsupported_attention_and_holes_fall_back(checkpoints, tmp_path, monkeypatch, caplog):
    trainer = _trainer(checkpoints[0], tmp_path, num_iterations=1, beta=0.0)
    episodes = _episodes(PROMPTS_EQUAL)
    padded = _update(trainer, episodes, None)
    ids = torch.cat([padded["inputs"]["prompt_ids"], padded["inputs"]["completion_ids"]], 1)
    mask = torch.cat([padded["inputs"]["prompt_mask"], padded["inputs"]["completion_mask"]], 1)
    width = padded["inputs"]["completion_ids"].shape[1]
    packer = trainer.update_packer = UpdatePacker()
    holed = mask.clone()
    holed[0, 3] = 0
    with caplog.at_level(logging.WARNING, logger="trainer.packing"):
        with torch.no_grad():
            want, _, _ = GRPOTrainer._get_per_token_logps_and_entropies(
                trainer, trainer.model, ids, holed, width)
            got, _, _ = trainer._get_per_token_logps_and_entropies(trainer.model, ids, holed, width)
        assert torch.equal(got, want) and packer.last_rows == []
        monkeypatch.setattr(packing, "PACKED_ATTENTION", frozenset({"flash_attention_2"}))
        with torch.no_grad():
            got, _, _ = trainer._get_per_token_logps_and_entropies(trainer.model, ids, mask, width)
    assert _max_diff(got, padded["logps"]) == 0
    messages = " | ".join(r.message for r in caplog.records)
    assert "holes" in messages and "'sink_flex' has no exact packed path" in messages


def test_pack_updates_switch(checkpoints, tmp_path):
    assert _trainer(checkpoints[0], tmp_path, pack_updates=False).update_packer is None
    trainer = _trainer(checkpoints[0], tmp_path / "plain", share_prefixes=False)
    _update(trainer, _shared_episodes(), trainer.update_packer)
    assert trainer.update_packer.last_rows == [[2], [1], [0], [3]]  # whole episodes, longest first, nothing shared
    trainer = _trainer(checkpoints[0], tmp_path / "on", max_packed_tokens=4096)
    assert trainer.update_packer.max_packed_tokens == 4096


def test_dummy_rows_even_out_forward_calls(checkpoints, tmp_path, monkeypatch):
    """A process with fewer rows than another tops up with dummy rows (every process makes the same forward calls);
    they change nothing."""
    trainer = _trainer(checkpoints[4], tmp_path, num_iterations=1)
    episodes = _episodes(PROMPTS_EQUAL)
    padded = _update(trainer, episodes, None)
    calls = []
    forward = packing.PackedForward.__call__
    monkeypatch.setattr(packing.PackedForward, "global_max", lambda self, v: [v[0], v[1] + 2] if len(v) > 1 else v)
    monkeypatch.setattr(packing.PackedForward, "__call__",
                        lambda self, row: calls.append(row.input_ids.shape) or forward(self, row))
    packed = _update(trainer, episodes, UpdatePacker())
    rows = len(trainer.update_packer.last_rows)
    assert calls.count((1, 2)) == 3 * 2  # 2 dummy rows in each of the reference, loss and check passes
    assert len(calls) == 2 * 4 + 3 * (rows + 2)  # + 4 probe calls for the policy and 4 for the reference
    assert _max_diff(packed["logps"], padded["logps"]) < TOL
    assert _max_diff(packed["inputs"]["ref_per_token_logps"], padded["inputs"]["ref_per_token_logps"]) < TOL
    for name, grad in padded["grads"].items():
        assert _max_diff(packed["grads"][name], grad) < TOL, name


def test_cpu_rows_hand_free_heap_pages_back(checkpoints, tmp_path, monkeypatch):
    """On CPU the backward of a packed pass calls the allocator's trim when it reaches each decoder layer of each row
    (glibc keeps a row's freed mid-size activations resident otherwise), for rows with enough activations; module
    hooks are removed after the pass."""
    trims = []
    monkeypatch.setattr(packing, "_malloc_trim", lambda: trims.append)
    trainer = _trainer(checkpoints[0], tmp_path, num_iterations=1, beta=0.0)
    episodes = _episodes(PROMPTS_EQUAL)
    _update(trainer, episodes, UpdatePacker())
    assert trims == []  # rows of at most 55 tokens x hidden 64: below RELEASE_MIN_BYTES
    monkeypatch.setattr(packing, "RELEASE_MIN_BYTES", 55 * 64 * 4)
    packed = _update(trainer, episodes, UpdatePacker())
    rows, layers = len(trainer.update_packer.last_rows), trainer.model.config.num_hidden_layers
    assert len(trims) == layers * rows + 1  # the loss pass's backward: each layer of each row, and once at its start
    assert all(not m._forward_hooks and not m._forward_pre_hooks for m in trainer.model.modules())
    assert torch.isfinite(packed["loss"])
