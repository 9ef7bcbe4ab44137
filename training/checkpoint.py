"""Training checkpoints (``runs/NAME/last.pt``, ``best.pt``): tensors and plain values only.

A checkpoint is a dict of tensors (the model's and Adam's state) and plain Python values
(dicts, lists, tuples, str, int, float, bool, None): the resolved config, the step, the
numpy RNG state (its integers), the provenance. It is read with
``torch.load(weights_only=True)``, whose unpickler builds nothing else, so a crafted file
cannot run code: it is refused before anything in it is used.
"""

from __future__ import annotations

import contextlib
import pickle
import re
from pathlib import Path

import torch

from puup.errors import InputError

# Keys every checkpoint written by `puup train` has; `model` holds the network's state dict.
REQUIRED_KEYS = ("model", "config")
# What to give instead, in the messages about other files.
_GIVE = "give a runs/NAME/*.pt file written by puup train"


def save_checkpoint(path: str | Path, checkpoint: dict) -> None:
    """Write ``checkpoint`` to ``path`` through a temporary file beside it (never half a file)."""
    from puup.io import atomic_path

    with atomic_path(path) as tmp:
        torch.save(checkpoint, tmp)


def load_checkpoint(path: str | Path, *, device: str = "cpu") -> dict:
    """The checkpoint dict at ``path``, loaded as tensors and plain values only.

    Raises InputError, one line naming the file, for a file that is not a checkpoint or
    that holds any other Python object (a pickle that would call code is refused unrun).
    Checkpoints written before config and provenance were plain values hold torch's
    version string class, the one class allowed besides what ``weights_only`` allows.
    """
    from torch.torch_version import TorchVersion

    # torch < 2.5 has no safe_globals: there only checkpoints written since are read.
    allow = getattr(torch.serialization, "safe_globals", None)
    try:
        with allow([TorchVersion]) if allow else contextlib.nullcontext():
            checkpoint = torch.load(str(path), map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        if refused:
            raise InputError(
                f"{path} is not a puup training checkpoint: it holds a Python object ({refused.group(1)}) other than "
                "tensors and plain values, so it was refused without running it"
            ) from None
        reason = re.search(r"WeightsUnpickler error: \s*(\S[^\n]*)", str(exc))
        raise InputError(f"{path} is not a puup training checkpoint ({reason.group(1) if reason else 'UnpicklingError'}); "
                         f"{_GIVE}") from None
    except Exception as exc:  # noqa: BLE001 - torch raises many types for files that are not checkpoints
        raise InputError(f"{path} is not a puup training checkpoint ({type(exc).__name__}: {_first_line(exc)}); {_GIVE}") from None
    if not isinstance(checkpoint, dict) or any(k not in checkpoint for k in REQUIRED_KEYS):
        raise InputError(f"{path} is not a puup training checkpoint: no {' and '.join(REQUIRED_KEYS)}")
    network = checkpoint["config"].get("network") if isinstance(checkpoint["config"], dict) else None
    if not isinstance(network, dict) or not isinstance(checkpoint["model"], dict):
        raise InputError(f"{path} is not a puup training checkpoint: its config has no network")
    return checkpoint


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [""])[0][:200]
