"""KV-cache reuse across turns: the same tokens as generating from scratch, the history read once, caches freed.

The reference is transformers' own `generate` on the whole prompt with no cache passed in, one prompt at a time.
Logits are sharpened (LM head x 20) so greedy decoding of a random tiny model has no near-ties.
"""

import contextlib
import itertools
import random
from unittest import mock

import pytest
import torch
from transformers import AutoModelForCausalLM, AutoTokenizer, GenerationConfig

import envs
from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer
from trainer.cached_generate import CachedGenerate

EOS = 2


def sharp_model(path, attn):
    model = AutoModelForCausalLM.from_pretrained(path, attn_implementation=attn).eval()
    with torch.no_grad():
        model.lm_head.weight.mul_(20)
    return model


def reference(model, config, prompt):
    ids = torch.tensor([prompt])
    out = model.generate(ids, attention_mask=torch.ones_like(ids), generation_config=config)[0, len(prompt):].tolist()
    return out[: out.index(EOS) + 1] if EOS in out else out


@pytest.mark.parametrize("arch,attn", [("sinkmoe", "sink_flex"), ("sinkmoe", "eager"), ("gpt_oss", "sink_flex"),
                                       ("qwen3", "sdpa"), ("qwen3", "sink_flex")])
def test_greedy_tokens_equal_generation_from_scratch(arch, attn, tiny_checkpoint):
    model = sharp_model(tiny_checkpoint(arch), attn)
    config = GenerationConfig(do_sample=False, max_new_tokens=10, eos_token_id=[EOS], pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS])
    torch.manual_seed(0)
    reset = torch.randint(5, 900, (200,)).tolist()  # longer than the sliding window (64) of the tiny models
    prompts = [reset, reset, reset[:-3] + [7, 8, 9]]  # a group of two sharing its reset prompt, and a third episode
    from modeling_sinkmoe.sink_flex import attention

    shared_reads, real = [], attention.flash_shared_prefix
    for turn in range(3):
        with mock.patch.object(attention, "flash_shared_prefix",
                               lambda *a: shared_reads.append([len(g[0]) for g in a[4].groups]) or real(*a)):
            got, _ = generate(prompts)
        assert got == [reference(model, config, p) for p in prompts], (arch, attn, turn)
        # sink_flex decodes the group's two rows reading their shared reset prompt once, on every turn (the
        # episodes' caches stay copies of it); other attention implementations never see the layout
        assert shared_reads == ([[2]] * len(shared_reads) if attn == "sink_flex" else []), (attn, turn)
        assert bool(shared_reads) == (attn == "sink_flex")
        shared_reads.clear()
        observations = [torch.randint(5, 900, (20 + 5 * i,)).tolist() for i in range(3)]
        prompts = [p + r + o for p, r, o in zip(prompts, got, observations, strict=True)]


@pytest.mark.parametrize("attn", ["sink_flex", "eager"])
def test_a_visible_prefix_survives_the_stacked_left_padded_decode(attn, tiny_checkpoint, tmp_path):
    """A SinkMoe with a visible prefix, prompts of unequal lengths: the batched decode left-pads the shorter rows'
    caches, and each row still sees its own first tokens (not pad slots) as the prefix, so greedy tokens equal each
    prompt generated alone, turn after turn."""
    model = AutoModelForCausalLM.from_pretrained(tiny_checkpoint(), visible_prefix_length=16, sliding_window=8)
    model.save_pretrained(tmp_path)
    model = sharp_model(tmp_path, attn)
    config = GenerationConfig(do_sample=False, max_new_tokens=8, eos_token_id=[EOS], pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS])
    torch.manual_seed(5)
    prompts = [torch.randint(5, 900, (n,)).tolist() for n in (60, 100, 75)]
    for turn in range(2):
        got, _ = generate(prompts)
        assert got == [reference(model, config, p) for p in prompts], (attn, turn)
        prompts = [p + r + torch.randint(5, 900, (9 + 4 * i,)).tolist() for i, (p, r) in enumerate(zip(prompts, got, strict=True))]


def test_history_is_read_once_and_the_shared_prompt_once(tiny_checkpoint):
    model = sharp_model(tiny_checkpoint(), "sink_flex")
    config = GenerationConfig(do_sample=False, max_new_tokens=6, min_new_tokens=6, eos_token_id=[EOS],
                              pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS])
    G, reset = 4, torch.randint(5, 900, (400,)).tolist()
    prompts = [reset] * G
    for _ in range(4):
        replies, _ = generate(prompts)
        prompts = [p + r + [11] * 30 for p, r in zip(prompts, replies, strict=True)]
    final = sum(len(p) for p in prompts)
    # Every token is read once, but the reset prompt: its first len - 1 tokens once for the whole group (its last
    # token is fed by each episode's generate). Never read: each episode's last sampled token and last 30 tokens.
    assert generate.processed_tokens == final - (G - 1) * (len(reset) - 1) - G * 31
    assert generate.processed_tokens / G <= 1.2 * final / G  # the target, per episode
    assert len(generate.entries) == G
    generate(prompts[:1])  # three episodes ended: their caches are dropped
    assert len(generate.entries) == 1


def test_cache_budget_falls_back_to_prefill_with_the_same_tokens(tiny_checkpoint):
    model = sharp_model(tiny_checkpoint(), "sink_flex")
    config = GenerationConfig(do_sample=False, max_new_tokens=6, eos_token_id=[EOS], pad_token_id=0)
    cached = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS], max_cached_tokens=100)
    prompt = torch.randint(5, 900, (150,)).tolist()
    first, _ = cached([prompt])
    assert cached.entries == []  # over the budget: nothing kept
    second, _ = cached([prompt + first[0] + [9, 9]])
    assert second == [reference(model, config, prompt + first[0] + [9, 9])]


def test_trainer_rollouts_with_and_without_kv_reuse_are_identical(tiny_checkpoint, tmp_path):
    """The trainer's own path: greedy episodes of the toy env (three turns) token for token, both ways."""
    path = tiny_checkpoint()
    tokenizer = AutoTokenizer.from_pretrained(path)
    episodes = {}
    for reuse in (True, False):
        model = sharp_model(path, "sink_flex")
        args = MultiTurnGRPOConfig(
            output_dir=str(tmp_path / str(reuse)), per_device_train_batch_size=4, num_generations=2, max_steps=1,
            max_new_tokens_per_turn=6, max_episode_tokens=1024, turn_truncation="continue", report_to=[],
            use_cpu=True, save_strategy="no", activation_checkpointing=False, disable_tqdm=True, max_turns=3,
            rollout_kv_cache=reuse, kv_cache_min_prompt_tokens=0, generation_kwargs={"do_sample": False},
            shuffle_dataset=False)
        trainer = MultiTurnGRPOTrainer(model, args, env_factory=envs.ToyToolEnv, train_dataset=envs.toy_tasks(4),
                                       processing_class=tokenizer)
        assert isinstance(trainer.rollout_worker.generate, CachedGenerate) == reuse
        episodes[reuse] = trainer.rollout_worker.run([{"task_id": "toy-0"}, {"task_id": "toy-0"},
                                                      {"task_id": "toy-1"}, {"task_id": "toy-1"}])
        if reuse:
            assert trainer.rollout_worker.generate.entries == []  # freed after the batch
    assert [e.token_ids for e in episodes[True]] == [e.token_ids for e in episodes[False]]
    assert [e.env_mask for e in episodes[True]] == [e.env_mask for e in episodes[False]]
    assert max(e.turns for e in episodes[True]) > 1


@pytest.mark.parametrize("attn", ["sink_flex", "eager"])
def test_sampled_logprobs_with_reuse_agree_with_the_training_forward(attn, tiny_checkpoint):
    """Sampling on a reused cache over several turns: each sampled token's logprob equals the one a full forward of
    the final sequence gives (TRL's old-logprob pass: temperature-scaled logits, no cache), in fp32."""
    model = AutoModelForCausalLM.from_pretrained(tiny_checkpoint(), attn_implementation=attn).eval()
    temperature = 0.7
    config = GenerationConfig(do_sample=True, temperature=temperature, top_k=0, top_p=1.0, max_new_tokens=8,
                              eos_token_id=[EOS], pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS], return_logprobs=True)
    torch.manual_seed(1)
    reset = torch.randint(5, 900, (150,)).tolist()
    prompts, sampled = [reset, reset], [[], []]  # sampled: (position, token, rollout logprob) per episode
    for _ in range(3):
        replies, logprobs = generate(prompts)
        for i, (p, r, lp) in enumerate(zip(prompts, replies, logprobs, strict=True)):
            assert len(lp) == len(r) > 0
            sampled[i] += [(len(p) + j, t, x) for j, (t, x) in enumerate(zip(r, lp, strict=True))]
        prompts = [p + r + torch.randint(5, 900, (15,)).tolist() for p, r in zip(prompts, replies, strict=True)]
    for prompt, tokens in zip(prompts, sampled, strict=True):
        with torch.no_grad():
            logits = model(torch.tensor([prompt]), use_cache=False).logits[0].float() / temperature
        train = logits.log_softmax(-1)
        diffs = [abs(train[pos - 1, tok].item() - x) for pos, tok, x in tokens]
        assert prompt[tokens[0][0]] == tokens[0][1]
        assert max(diffs) < 1e-4, max(diffs)


def test_one_batched_decode_per_turn_and_rows_that_stop_early_keep_their_own_keys(tiny_checkpoint):
    """All prompts of a turn decode in one `generate`; a row that ends steps before the others (its keys are then
    followed by padding in the batch) continues next turn exactly as a from-scratch generate would."""
    model = sharp_model(tiny_checkpoint(), "sink_flex")
    torch.manual_seed(3)
    prompts = [torch.randint(5, 900, (n,)).tolist() for n in (120, 90, 150)]
    free = GenerationConfig(do_sample=False, max_new_tokens=12, eos_token_id=[EOS], pad_token_id=0)
    free_replies = [reference(model, free, p) for p in prompts]
    stop = free_replies[0][1]  # row 0 stops after two tokens; the others, which never emit it, run on
    assert all(stop not in r for r in free_replies[1:]) and EOS not in free_replies[0][:2]
    config = GenerationConfig(do_sample=False, max_new_tokens=12, eos_token_id=[stop, EOS], pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [stop, EOS])
    for turn in range(3):
        with mock.patch.object(model, "generate", wraps=model.generate) as spy:
            got, _ = generate(prompts)
        assert spy.call_count == 1, turn
        if turn == 0:
            assert len(got[0]) == 2 < min(len(got[1]), len(got[2]))
        assert got == [reference(model, config, p) for p in prompts], turn
        prompts = [p + r + torch.randint(5, 900, (7 + 3 * i,)).tolist() for i, (p, r) in enumerate(zip(prompts, got, strict=True))]


def test_prefill_runs_are_the_cheapest_split_of_the_sorted_rows():
    """Against brute force over every split of the rows into contiguous runs."""
    from trainer.cached_generate import _prefill_runs

    def cost(runs, gaps, call):
        return sum(call + (r1 - r0) * gaps[r0] for r0, r1 in runs if gaps[r0])

    def splits(n):  # every split of range(n) into contiguous runs
        for cuts in itertools.product([False, True], repeat=n - 1):
            edges = [0, *[i + 1 for i, c in enumerate(cuts) if c], n]
            yield list(itertools.pairwise(edges))

    rng = random.Random(0)
    for _ in range(60):
        n, call = rng.randint(1, 7), rng.choice([0, 1, 64, 500])
        gaps = sorted((rng.choice([0, rng.randint(1, 400)]) for _ in range(n)), reverse=True)
        runs = _prefill_runs(gaps, call)
        assert [r for run in runs for r in range(*run)] == list(range(n))  # every row once, in order
        assert cost(runs, gaps, call) == min(cost(s, gaps, call) for s in splits(n)), (gaps, call, runs)
    assert _prefill_runs([300, 290, 20, 18, 0, 0], 64) == [(0, 2), (2, 4), (4, 6)]


def test_a_cropped_growing_cache_writes_into_its_own_room_and_a_selected_one_keeps_its_rows():
    """`crop` keeps the buffers, so the next update writes in place; after a batch select (which replaces the
    tensors) a crop must not bring back the old buffers' rows. The reference is plain tensor slicing."""
    from trainer.cached_generate import _cache

    g = torch.Generator().manual_seed(0)
    keys, values = (torch.randn(3, 2, 6, 4, generator=g) for _ in range(2))
    cache = _cache(reserve=4)
    cache.update(keys, values, 0)
    buffer = cache.layers[0]._buffers[0]
    cache.crop(-2)
    new_k, new_v = (torch.randn(3, 2, 1, 4, generator=g) for _ in range(2))
    k, v = cache.update(new_k, new_v, 0)
    assert cache.layers[0]._buffers[0] is buffer  # written in place, not reallocated
    assert torch.equal(k, torch.cat([keys[:, :, :4], new_k], 2)) and torch.equal(v, torch.cat([values[:, :, :4], new_v], 2))

    cache.batch_select_indices(torch.tensor([2, 0]))
    cache.crop(-1)
    k, v = cache.update(new_k[:2], new_v[:2], 0)
    assert torch.equal(k, torch.cat([keys[[2, 0], :, :4], new_k[:2]], 2))
    assert torch.equal(v, torch.cat([values[[2, 0], :, :4], new_v[:2]], 2))


def test_a_turn_prefills_its_rows_in_one_batched_forward(tiny_checkpoint):
    """Rows lacking different numbers of tokens line up in one forward (the shorter re-read cached tokens): greedy
    tokens still equal each prompt generated alone, and the turn's prefill is one forward over all rows."""
    model = sharp_model(tiny_checkpoint(), "sink_flex")
    config = GenerationConfig(do_sample=False, max_new_tokens=6, eos_token_id=[EOS], pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS])
    torch.manual_seed(4)
    prompts = [torch.randint(5, 900, (n,)).tolist() for n in (130, 100, 160)]
    got, _ = generate(prompts)
    forwards = []  # the token shape of every forward, as the embedding sees it
    model.get_input_embeddings().register_forward_hook(lambda module, args, out: forwards.append(args[0].shape))
    for turn in range(2):
        prompts = [p + r + torch.randint(5, 900, (9 + 6 * i,)).tolist()
                   for i, (p, r) in enumerate(zip(prompts, got, strict=True))]
        forwards.clear()
        got, _ = generate(prompts)
        # each row lacks its observation's tokens (its last reply token was cached as the decode fed it)
        assert [tuple(s) for s in forwards if s[1] > 1] == [(3, 21)], turn
        assert got == [reference(model, config, p) for p in prompts], turn


def test_a_row_that_rereads_part_of_its_shared_prompt_leaves_its_group(tiny_checkpoint):
    """Three episodes of one reset prompt; next turn one lacks 5 tokens and two lack 150, prefilled in one run (a
    forward priced at any number of tokens), so the first re-reads 145 tokens of its copy of the prompt. Its keys
    there are recomputed, no longer copies bit for bit: the decode groups only the other two, and every row's
    greedy tokens still equal generation from scratch."""
    from modeling_sinkmoe.sink_flex import attention

    model = sharp_model(tiny_checkpoint(), "sink_flex")
    config = GenerationConfig(do_sample=False, max_new_tokens=6, eos_token_id=[EOS], pad_token_id=0)
    generate = CachedGenerate(lambda: contextlib.nullcontext(model), config, [EOS])
    generate.PREFILL_CALL_TOKENS = 10**6
    torch.manual_seed(6)
    reset = torch.randint(5, 900, (200,)).tolist()
    prompts, groups, real = [reset] * 3, [], attention.flash_shared_prefix
    for turn in range(2):
        with mock.patch.object(attention, "flash_shared_prefix",
                               lambda *a: groups.append([len(g[0]) for g in a[4].groups]) or real(*a)):
            got, _ = generate(prompts)
        assert got == [reference(model, config, p) for p in prompts], turn
        assert groups and all(g == [3 - turn] for g in groups), (turn, groups)
        groups.clear()
        prompts = [p + r + torch.randint(5, 900, (n,)).tolist()
                   for p, r, n in zip(prompts, got, (5, 150, 150), strict=True)]
