"""The SFT warm start: its token stream is the rollout worker's, loss falls on agent tokens only, bad input fails fast.

The parity check is independent of `trainer.expert`: the ids and labels come out of TRL's own SFT data pipeline
(dataset preparation + collator), the sampled segments are replayed verbatim as a scripted policy through the
`RolloutWorker` on the real tau2 env, and the text is compared with the chat template's rendering of the messages.
"""

import json
import shutil
import sys
from functools import partial
from pathlib import Path

import gymnasium
import pytest
import yaml
from transformers import AutoTokenizer

import envs  # noqa: F401  (registers the ids)
from trainer.budget import EXPERT_BUDGET
from trainer.rendering import ChatRenderer
from trainer.rollout import RolloutWorker

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import recipe_utils as ru  # noqa: E402
import sft_warmstart  # noqa: E402

RETAIL = ["--task_ids", "105", "113", "--max_steps", "1", "--disable_tqdm", "true"]


def segments(mask: list[int]) -> list[tuple[int, int]]:
    """(start, end) of every run of 1s."""
    runs, start = [], None
    for i, m in enumerate([*mask, 0]):
        if m and start is None:
            start = i
        elif not m and start is not None:
            runs.append((start, i))
            start = None
    return runs


class Replay:
    """A scripted policy: returns the given id lists, one per generate call (a single episode)."""

    def __init__(self, turns):
        self.turns = list(turns)

    def __call__(self, prompts):
        return [self.turns.pop(0)], None


@pytest.fixture(scope="module")
def sft(tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("sft") / "run"
    trainer, summary = sft_warmstart.build([*RETAIL, "--model_name_or_path", str(tiny_checkpoint()),
                                            "--output_dir", str(out)])
    return trainer, summary


def test_sft_ids_and_mask_equal_what_the_rollout_worker_records(sft, tiny_checkpoint):
    trainer, summary = sft
    tokenizer = AutoTokenizer.from_pretrained(tiny_checkpoint())
    collate = trainer.data_collator
    rows = [collate([trainer.train_dataset[i]]) for i in range(len(trainer.train_dataset))]
    assert [t["task_id"] for t in summary["tasks"]] == ["105", "113"]
    for row, task in zip(rows, summary["tasks"], strict=True):
        ids = row["input_ids"][0][row["attention_mask"][0].bool()].tolist()
        labels = row["labels"][0][row["attention_mask"][0].bool()].tolist()
        mask = [int(label != -100) for label in labels]
        assert all(label in (-100, i) for label, i in zip(labels, ids, strict=True))
        turns = [ids[a:b] for a, b in segments(mask)]
        assert len(turns) == task["turns"] >= 4 and all(t[-1] == tokenizer.eos_token_id for t in turns)

        worker = RolloutWorker(partial(gymnasium.make, "SinkFlex/Tau2Retail-v0"),
                               ChatRenderer(tokenizer, [tokenizer.eos_token_id]), Replay(turns),
                               EXPERT_BUDGET)
        (episode,) = worker.run([{"task_id": task["task_id"]}])
        assert episode.reason == "complete" and episode.reward == 1.0
        assert episode.token_ids == ids
        assert [0] * len(episode.prompt_ids) + episode.env_mask == mask

        # The same ids are the chat template's rendering of the conversation; the trained ids are the agent's turns.
        text = tokenizer.apply_chat_template(episode.messages, tools=episode.tools, tokenize=False)
        assert tokenizer.decode(ids) + "\n" == text
        for turn, message in zip(turns, [m for m in episode.messages if m["role"] == "assistant"], strict=True):
            decoded = tokenizer.decode(turn)
            assert decoded.endswith("<|im_end|>")
            body = message["content"] or ""
            if message.get("tool_calls"):
                assert '"name": "' + message["tool_calls"][0]["function"]["name"] in decoded
            else:
                assert decoded == body + "<|im_end|>"


def test_sft_loss_is_on_agent_tokens_only(sft):
    trainer, _ = sft
    row = trainer.data_collator([trainer.train_dataset[0]])
    labels = row["labels"][0]
    trained = int((labels != -100).sum())
    total = int(row["attention_mask"][0].sum())
    assert 0 < trained < total / 10  # ~300 agent tokens in a ~7.7K-token episode


def test_sft_run_trains_and_saves_a_loadable_model(tiny_checkpoint, tmp_path):
    out = tmp_path / "run"
    summary = sft_warmstart.main(["--task_ids", "105", "--max_steps", "3", "--learning_rate", "1e-2",
                                  "--logging_steps", "1", "--disable_tqdm", "true",
                                  "--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(out)])
    assert summary["steps"] == 3 and summary["last_loss"] < summary["first_loss"]
    saved = json.loads((out / "config.json").read_text())
    assert saved["output_router_logits"] is False  # SFTTrainer's aux-loss switch is not shipped into generation
    from modeling_sinkmoe.loading import load_model_and_tokenizer

    model, tokenizer = load_model_and_tokenizer(out)
    assert tokenizer.chat_template and model.config.model_type == "sinkmoe"
    assert json.loads((out / "sft_summary.json").read_text())["tasks"][0]["task_id"] == "105"


def test_packed_sft_run_equals_the_padded_one(tiny_checkpoint, tmp_path, monkeypatch):
    """`--pack_episodes true`: two retail expert episodes a step, their shared policy prompt computed once in one
    prefix-tree row; the same loss as TRL's padded SFT of the same batch (gradients: tests/test_packed_sft.py).
    Both fit TRL's LM-head tile, here at its 256-token floor, so each ~8K-token episode spans many tiles."""
    from trl.kernels import chunked_logprob

    from trainer import PackedSFTTrainer, adapter

    monkeypatch.setattr(adapter, "LM_HEAD_TILE_ELEMENTS", 1)
    losses = {}
    for pack in ("true", "false"):
        monkeypatch.setattr(chunked_logprob, "TOKEN_CHUNK_SIZE", 4096)
        trainer, _ = sft_warmstart.build([
            "--task_ids", "105", "88", "--max_steps", "1", "--learning_rate", "1e-2", "--per_device_train_batch_size",
            "2", "--logging_steps", "1", "--disable_tqdm", "true", "--pack_episodes", pack, "--seed", "0",
            "--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(tmp_path / pack)])
        assert isinstance(trainer, PackedSFTTrainer) == (pack == "true")
        assert chunked_logprob.TOKEN_CHUNK_SIZE == 256
        trainer.train()
        losses[pack] = [row["loss"] for row in trainer.state.log_history if "loss" in row]
        if pack == "true":
            assert [len(r) for r in trainer.update_packer.last_rows] == [2]  # both episodes in one tree row
    assert len(losses["true"]) == 1 and losses["true"] == pytest.approx(losses["false"], rel=1e-4)


def fails_with(capsys, *argv) -> str:
    capsys.readouterr()  # drop what fixtures printed
    with pytest.raises(SystemExit) as exit_info:
        ru.run_main(lambda: sft_warmstart.main(list(argv)))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and len(err.splitlines()) == 1, err
    return err


def test_bad_input_fails_before_training_and_writes_nothing(tiny_checkpoint, tmp_path, capsys):
    model = ["--model_name_or_path", str(tiny_checkpoint())]
    out = tmp_path / "run"
    assert "unknown retail task ids: nope, 9999" in fails_with(
        capsys, *model, "--task_ids", "105", "nope", "9999", "--output_dir", str(out))
    # A turn limit no expert episode fits in: nothing is solvable. It is set once, as the budget's max_turns.
    assert "no expert-solvable task" in fails_with(
        capsys, *model, "--task_ids", "105", "--max_turns", "1", "--output_dir", str(out))
    assert "set it once" in fails_with(
        capsys, *model, "--task_ids", "105", "--env_kwargs", '{"user": "scripted", "max_turns": 1}',
        "--output_dir", str(out))
    no_template = tmp_path / "no-template"
    shutil.copytree(tiny_checkpoint(), no_template)
    (no_template / "chat_template.jinja").unlink(missing_ok=True)
    config = json.loads((no_template / "tokenizer_config.json").read_text())
    config.pop("chat_template", None)
    (no_template / "tokenizer_config.json").write_text(json.dumps(config))
    assert "has no chat template" in fails_with(
        capsys, "--model_name_or_path", str(no_template), "--task_ids", "105", "--output_dir", str(out))
    # A template that is not prefix-preserving (the system header counts the messages) cannot carry the episodes.
    counting = tmp_path / "counting-template"
    shutil.copytree(tiny_checkpoint(), counting)
    template = (counting / "chat_template.jinja").read_text()
    (counting / "chat_template.jinja").write_text(template.replace("You are Qwen", "{{ messages | length }} You are Qwen"))
    assert "cannot" in fails_with(
        capsys, "--model_name_or_path", str(counting), "--task_ids", "105", "--output_dir", str(out))
    assert not out.exists()


def test_warm_start_build_is_deterministic(tiny_checkpoint, tmp_path):
    import hashlib

    digests = []
    for run in ("a", "b"):
        out = tmp_path / run
        sft_warmstart.main(["--task_ids", "105", "88", "--max_steps", "2", "--disable_tqdm", "true",
                            "--model_name_or_path", str(tiny_checkpoint()), "--output_dir", str(out)])
        digests.append(hashlib.sha256((out / "model.safetensors").read_bytes()).hexdigest())
    assert digests[0] == digests[1]


def test_cached_warm_start_is_built_once_and_atomically(monkeypatch, tmp_path):
    """`sft_warmstart.warm_start_checkpoint` (stubbed SFT) builds only while the cache holds no complete folder, replaces an
    incomplete one, and leaves no temporary folder behind."""
    calls = []

    def fake_sft(argv):
        out = Path(argv[argv.index("--output_dir") + 1])
        calls.append(out)
        (out / "model.safetensors").write_bytes(b"weights")

    monkeypatch.setenv("SINKFLEX_CACHE", str(tmp_path))
    monkeypatch.setattr(sft_warmstart, "main", fake_sft)
    first = sft_warmstart.warm_start_checkpoint()
    (first / "model.safetensors").write_bytes(b"half")
    (first / ru.COMPLETE_MARKER).unlink()  # as a copy left by an older, interrupted build would be
    again = sft_warmstart.warm_start_checkpoint()
    assert again == first and len(calls) == 2 and (again / "model.safetensors").read_bytes() == b"weights"
    assert sft_warmstart.warm_start_checkpoint() == first and len(calls) == 2
    assert [p.name for p in tmp_path.iterdir()] == [first.name]


def test_sft_records_synthesized_tasks(tiny_checkpoint, tmp_path):
    """The shipped synthesized config (no task_ids: its split) records the first tasks of synth-train."""
    trainer, summary = sft_warmstart.build(["--config", str(ROOT / "recipes/configs/sft_synth_cpu.yaml"),
                                            "--num_tasks", "2", "--max_steps", "1",
                                            "--disable_tqdm", "true", "--model_name_or_path", str(tiny_checkpoint()),
                                            "--output_dir", str(tmp_path / "run")])
    assert [t["task_id"] for t in summary["tasks"]] == ru.task_set("retail", "synth-train", None, 2)["task_id"]
    assert len(trainer.train_dataset) == 2 and all(t["agent_tokens"] > 0 for t in summary["tasks"])


@pytest.mark.parametrize("path", sorted((ROOT / "recipes" / "configs").glob("sft_*.yaml")), ids=lambda p: p.stem)
def test_sft_config_parses(path, tmp_path):
    script, args, model_args = sft_warmstart.parse_args(["--config", str(path), "--output_dir", str(tmp_path)])
    assert args.max_steps > 0 and (script.task_ids or script.split)
    assert not script.pack_episodes or args.per_device_train_batch_size > 1  # packing one episode saves nothing


@pytest.mark.parametrize("path", [p for p in sorted((ROOT / "recipes" / "configs").glob("sft_*.yaml"))
                                  if yaml.safe_load(p.read_text()).get("use_peft")], ids=lambda p: p.stem)
def test_sft_lora_config_targets_every_layer_of_its_model(path, tmp_path, tiny_checkpoint):
    """A LoRA SFT config's target modules exist in every decoder layer of the architecture it trains (SmolLM2 is a
    Llama: the tiny Llama has its module names), and only the adapters train."""
    from peft import get_peft_model
    from transformers import AutoModelForCausalLM
    from trl import get_peft_config

    _, _, model_args = sft_warmstart.parse_args(["--config", str(path), "--output_dir", str(tmp_path)])
    arch = {"smollm2": "llama"}[model_args.model_name_or_path]
    model = AutoModelForCausalLM.from_pretrained(tiny_checkpoint(arch))
    names = [n for n, p in get_peft_model(model, get_peft_config(model_args)).named_parameters() if p.requires_grad]
    assert names and all("lora_" in n for n in names)
    for target in model_args.lora_target_modules:
        assert sum(f".{target}.lora_A" in n for n in names) == model.config.num_hidden_layers, target
