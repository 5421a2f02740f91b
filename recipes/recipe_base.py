"""The recipes' bottom floor: the one-line error a recipe exits with, the cache folder, and atomic folder writes.

Everything in `recipes/` may import it; it imports nothing of the project but `trainer.episode` (for the error a
run that lost every episode ends with).
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

COMPLETE_MARKER = "CHECKPOINT_COMPLETE"


class RecipeError(Exception):
    """A problem with the user's input, reported as one line and a non-zero exit before any training starts."""


def run_main(main: Callable[[], object]) -> None:
    """Run a recipe's main; a RecipeError becomes `error: ...` on stderr and exit status 2, a run that stopped
    because every episode of a batch failed (`trainer.episode.AllEpisodesFailed`) the same with exit status 1."""
    from trainer.episode import AllEpisodesFailed

    try:
        main()
    except RecipeError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    except AllEpisodesFailed as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(1)
    finally:
        end_distributed()


def end_distributed() -> None:
    """Destroy the default process group, if any, while the interpreter is still whole (what accelerate's
    `end_training` does). A gloo group left to the interpreter's teardown sometimes aborts the process at exit
    ("terminate called without an active exception", SIGABRT): its worker threads still hold tensors (PyTorch issues
    179291 and 190489), and a finished run would exit -6 instead of 0."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def cache_dir() -> Path:
    root = os.environ.get("SINKFLEX_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME", "~/.cache"), "sinkflex-rl")
    return Path(root).expanduser()


def write_folder_atomic(path: Path, write) -> Path:
    """Run `write(folder)` on a temporary folder beside `path`, mark it complete and rename it to `path` (an
    incomplete folder already there is replaced).

    An interruption leaves `path` as it was and removes the temporary folder. If another process finished the same
    folder first, its copy is kept.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would hide a shared cache folder from other users
    try:
        write(tmp)
        (tmp / COMPLETE_MARKER).touch()
        if not (path / COMPLETE_MARKER).exists():
            shutil.rmtree(path, ignore_errors=True)
        try:
            os.replace(tmp, path)
        except OSError:
            if not (path / COMPLETE_MARKER).exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return path
