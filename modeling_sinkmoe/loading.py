"""Load any causal-LM checkpoint (local folder or hub id) with its tokenizer, failing early and clearly.

transformers' own errors for a folder without tokenizer files mention sentencepiece and slow tokenizers; a user who
saved only the model needs to hear that the tokenizer is missing, before any model weights are read.
"""

from pathlib import Path

from transformers import AutoModelForCausalLM, AutoTokenizer, PreTrainedModel, PreTrainedTokenizerBase

TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "tokenizer.model", "vocab.json")


def load_model_and_tokenizer(
    name_or_path: str | Path, attn_implementation: str = "sink_flex", **model_kwargs
) -> tuple[PreTrainedModel, PreTrainedTokenizerBase]:
    path = Path(name_or_path)
    if path.is_dir() and not any((path / f).exists() for f in TOKENIZER_FILES):
        raise OSError(
            f"{name_or_path} holds no tokenizer (none of {', '.join(TOKENIZER_FILES)}); "
            "save one beside the model with tokenizer.save_pretrained()"
        )
    tokenizer = AutoTokenizer.from_pretrained(name_or_path)
    model = AutoModelForCausalLM.from_pretrained(name_or_path, attn_implementation=attn_implementation, **model_kwargs)
    return model, tokenizer
