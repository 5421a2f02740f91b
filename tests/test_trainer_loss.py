"""The trainer's loss on a fixed multi-turn buffer equals a hand computation of the paper's objective, and the
sequences it scores are the episodes' token sequences, token for token.

Buffer: 2 tasks x G=3 episodes of 1 or 3 turns (unequal lengths), `num_iterations=2` (the second step reuses the
buffer with updated weights, so ratios move off 1 and get clipped), beta > 0 with a reference model. The hand
computation runs each sequence alone (no padding) through plain eager `forward` + `log_softmax` with the weights the
trainer had at each step; it shares no code with TRL or trainer/, and its loss mask comes from the replies the
rollout worker's generate calls returned (recorded), not from the episodes' env_mask. The trainer runs once with
eager and once with sink_flex attention.
Tolerance: float32 with left padding and a fused LM head in the trainer vs unpadded plain forwards here (agreement
about 1e-5 relative); the KL term alone is larger than the loss and 40+ tokens are clipped, so a missing term, a
missing clip or a wrong normalizer shows.
"""

import copy

import gymnasium as gym
import pytest
import torch
from datasets import Dataset
from transformers import AutoModelForCausalLM, AutoTokenizer

from trainer import MultiTurnGRPOConfig, MultiTurnGRPOTrainer
from trainer.adapter import scored_sequences

G, BETA, EPS, LR = 3, 0.2, 0.2, 0.05


class TurnsEnv(gym.Env):
    """Task `n-<k>` needs k text replies; reward: share of vowels in the agent's text (varies within a group)."""

    def reset(self, *, seed=None, options=None):
        self.left, self.text = int(options["task_id"].split("-")[1]), ""
        return [{"role": "user", "content": "Talk to me."}], {"tools": None}

    def step(self, action):
        self.text += action["content"] if isinstance(action, dict) else action
        self.left -= 1
        if self.left == 0:
            reward = sum(c in "aeiou" for c in self.text) / max(len(self.text), 1)
            return [{"role": "user", "content": "###STOP###"}], reward, True, False, {"reward_info": {"r": reward}}
        return [{"role": "user", "content": "More."}], 0.0, False, False, {}


def sequence_logps(model, ids, start):
    """Log-probabilities of ids[start:] given their prefix."""
    with torch.no_grad():
        logits = model(torch.tensor([ids])).logits[0].float()
    logp = torch.log_softmax(logits[:-1], dim=-1).gather(-1, torch.tensor(ids[1:])[:, None])[:, 0]
    return logp[start - 1:]


def sampled_mask(episode, replies) -> list[int]:
    """1 where a token was returned by a generate call (recorded at the worker), 0 elsewhere: built from what the
    policy sampled, not from the episode's own env_mask."""
    ids, mask = episode.token_ids, [0] * len(episode.token_ids)
    for prompt, reply in replies:
        n = len(prompt)
        if ids[:n] == prompt and reply and ids[n : n + len(reply)] == reply[: len(ids) - n]:
            mask[n : n + len(reply)] = [1] * len(ids[n : n + len(reply)])
    return mask


@pytest.fixture(scope="module", params=["eager", "sink_flex"])
def run(request, tiny_checkpoint, tmp_path_factory):
    path = tiny_checkpoint()
    model = AutoModelForCausalLM.from_pretrained(path, attn_implementation=request.param)
    tokenizer = AutoTokenizer.from_pretrained(path)
    args = MultiTurnGRPOConfig(
        output_dir=str(tmp_path_factory.mktemp("loss")), per_device_train_batch_size=2 * G, num_generations=G,
        num_iterations=2, beta=BETA, epsilon=EPS, learning_rate=LR, max_steps=2, max_new_tokens_per_turn=5,
        max_episode_tokens=256, turn_truncation="continue", report_to=[], use_cpu=True, logging_steps=1,
        save_strategy="no", activation_checkpointing=False, seed=3, lr_scheduler_type="constant", disable_tqdm=True,
    )
    data = Dataset.from_dict({"task_id": ["n-1", "n-3"]})
    trainer = MultiTurnGRPOTrainer(model, args, env_factory=TurnsEnv, train_dataset=data, processing_class=tokenizer)
    calls = []
    original = trainer.compute_loss

    def recording(model, inputs, *a, **kw):
        weights = copy.deepcopy(trainer.accelerator.unwrap_model(model).state_dict())
        loss = original(model, inputs, *a, **kw)
        calls.append({"inputs": inputs, "weights": weights, "loss": loss.item()})
        return loss

    trainer.compute_loss = recording
    replies = []
    generate = trainer.rollout_worker.generate

    def recording_generate(prompts):
        ids, logprobs = generate(prompts)
        replies.extend((list(p), list(r)) for p, r in zip(prompts, ids, strict=True))
        return ids, logprobs

    trainer.rollout_worker.generate = recording_generate
    trainer.train()
    return trainer, calls, path, [sampled_mask(e, replies) for e in trainer.last_episodes]


def test_scored_sequences_are_the_episodes(run):
    trainer, calls, _, masks = run
    episodes = trainer.last_episodes
    expected = sorted((e.token_ids, m) for e, m in zip(episodes, masks, strict=True))
    assert all(sum(m) > 0 for m in masks)
    for call in calls:
        assert sorted(scored_sequences(call["inputs"])) == expected
    assert len({len(e) for e in episodes}) > 1 and {e.turns for e in episodes} == {1, 3}


def test_loss_matches_hand_computation(run):
    trainer, calls, path, masks = run
    episodes = trainer.last_episodes
    assert len(calls) == 2 and len(episodes) == 2 * G

    def policy(weights):
        m = AutoModelForCausalLM.from_pretrained(path, attn_implementation="eager")
        m.load_state_dict(weights)
        return m.eval()

    old, new = policy(calls[0]["weights"]), policy(calls[1]["weights"])
    ref = AutoModelForCausalLM.from_pretrained(path, attn_implementation="eager").eval()
    rewards = torch.tensor([e.reward for e in episodes]).view(-1, G)
    advantages = ((rewards - rewards.mean(1, keepdim=True)) / (rewards.std(1, keepdim=True) + 1e-4)).flatten()
    assert advantages.abs().sum() > 0

    for model_at_step, call in ((old, calls[0]), (new, calls[1])):
        total, tokens, clipped = 0.0, 0, 0
        for e, a, sampled in zip(episodes, advantages, masks, strict=True):
            start = len(e.prompt_ids)
            mask = torch.tensor(sampled[start:], dtype=torch.bool)
            logp = sequence_logps(model_at_step, e.token_ids, start)
            logp_old = sequence_logps(old, e.token_ids, start)
            logp_ref = sequence_logps(ref, e.token_ids, start)
            ratio = torch.exp(logp - logp_old)
            surrogate = torch.minimum(ratio * a, torch.clamp(ratio, 1 - EPS, 1 + EPS) * a)
            kl = torch.exp(logp_ref - logp) - (logp_ref - logp) - 1
            total += (-surrogate + BETA * kl)[mask].sum().item()
            tokens += int(mask.sum())
            clipped += int(((ratio - 1).abs() > EPS)[mask].sum())
        assert call["loss"] == pytest.approx(total / tokens, rel=5e-5, abs=1e-7)
    assert clipped > 0  # the second iteration exercises the clipped branch
