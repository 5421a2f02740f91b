"""Packed SFT (`trainer.PackedSFTTrainer`): the loss and every gradient equal TRL's `SFTTrainer` on the same padded
batch, for episodes that share a prefix (computed once as a prefix tree with sink_flex) and for eager attention
(packed documents, no sharing); evaluation stays TRL's."""

import pytest
import torch
from datasets import Dataset
from transformers import AutoModelForCausalLM, AutoTokenizer
from trl import SFTConfig, SFTTrainer
from trl.kernels import chunked_logprob

from trainer import PackedSFTTrainer, adapter


def episodes(vocab: int, seed: int = 0) -> Dataset:
    """Three episodes sharing a 48-token prefix (a policy prompt), with their own tails; loss on parts of the tails."""
    g = torch.Generator().manual_seed(seed)
    prefix = torch.randint(3, vocab, (48,), generator=g).tolist()
    rows = []
    for n in (20, 33, 9):
        tail = torch.randint(3, vocab, (n,), generator=g).tolist()
        mask = [0] * 48 + [int(i % 5 != 0) for i in range(n)]
        rows.append({"input_ids": prefix + tail, "assistant_masks": mask})
    return Dataset.from_list(rows)


def trainer_for(cls, path, attn, tmp_path, **kwargs):
    torch.manual_seed(0)
    model = AutoModelForCausalLM.from_pretrained(path, attn_implementation=attn, dtype=torch.float32)
    tok = AutoTokenizer.from_pretrained(path)
    args = SFTConfig(output_dir=str(tmp_path / cls.__name__), per_device_train_batch_size=3, max_steps=1,
                     report_to=[], use_cpu=True, bf16=False, max_length=None, shuffle_dataset=False,
                     assistant_only_loss=False, completion_only_loss=None, dataloader_drop_last=False)
    return cls(model, args=args, train_dataset=episodes(len(tok)), processing_class=tok, **kwargs)


def loss_and_grads(trainer, num_items):
    trainer.model.train()
    trainer.current_gradient_accumulation_steps = 1  # set by the training loop; the loss divides the aux term by it
    batch = trainer._prepare_inputs(next(iter(trainer.get_train_dataloader())))
    n = None if num_items is None else (batch["labels"][:, 1:] != -100).sum()
    loss = trainer.compute_loss(trainer.model, batch, num_items_in_batch=n)
    loss.backward()
    return loss.detach(), {k: p.grad.clone() for k, p in trainer.model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("attn", ["sink_flex", "eager"])
@pytest.mark.parametrize("num_items", [None, "counted"])
def test_packed_sft_loss_and_gradients_equal_trls(attn, num_items, tiny_checkpoint, tmp_path):
    path = tiny_checkpoint("sinkmoe")
    reference = trainer_for(SFTTrainer, path, attn, tmp_path)
    packed = trainer_for(PackedSFTTrainer, path, attn, tmp_path)
    ref_loss, ref_grads = loss_and_grads(reference, num_items)
    loss, grads = loss_and_grads(packed, num_items)
    assert packed.update_packer.last_rows, "the packed path did not run"
    if attn == "sink_flex":  # the shared prefix is one node of a tree: one row, fewer tokens than the batch
        assert len(packed.update_packer.last_rows) == 1
    assert reference.aux_loss_enabled == packed.aux_loss_enabled
    torch.testing.assert_close(loss, ref_loss, rtol=1e-5, atol=1e-6)
    assert grads.keys() == ref_grads.keys() and len(grads) > 0
    for name, grad in grads.items():
        torch.testing.assert_close(grad, ref_grads[name], rtol=1e-4, atol=1e-6, msg=name)


def test_packed_sft_trains_and_evaluates(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(adapter, "LM_HEAD_TILE_ELEMENTS", 1600)  # fewer logits than 256 tokens' worth
    trainer = trainer_for(PackedSFTTrainer, tiny_checkpoint("sinkmoe"), "sink_flex", tmp_path,
                          eval_dataset=episodes(100, seed=1))
    assert chunked_logprob.TOKEN_CHUNK_SIZE == 256  # tiles stay at least 256 tokens
    trainer.args.logging_steps = 1
    trainer.train()
    assert trainer.state.global_step == 1 and trainer.update_packer.last_rows
    logged = [row for row in trainer.state.log_history if "loss" in row]
    assert logged and logged[0]["loss"] > 0 and logged[0]["num_tokens"] > 0
    assert trainer.evaluate()["eval_loss"] > 0  # evaluation: TRL's padded forward
