"""Shared pytest setup: offline litellm (imported by tau2), CUDA skips, and tiny checkpoints built once per session."""

import os

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import pytest  # noqa: E402
import torch  # noqa: E402


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """Build (once per session) and return the folder of a tiny random-init checkpoint of an architecture."""
    from modeling_sinkmoe.tiny import build_tiny_checkpoint

    built = {}

    def get(arch: str = "sinkmoe"):
        if arch not in built:
            built[arch] = build_tiny_checkpoint(tmp_path_factory.mktemp(f"tiny_{arch}"), arch)
        return built[arch]

    return get
