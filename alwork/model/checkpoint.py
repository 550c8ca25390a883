"""Checkpoints that carry their config, variant and content hashes.

A checkpoint is a ``torch.save`` dict. ``config_hash`` identifies the resolved config the
weights were trained with (resume refuses a different one); ``weights_hash`` is a SHA-256
over the model's tensors, so a corrupted or swapped file is detected on load. Files are
written atomically: a crash mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Any

import torch

from alwork.errors import AlworkError
from alwork.fileio import atomic_path, writing

FORMAT = "alwork-checkpoint/1"


def config_hash(config: dict[str, Any]) -> str:
    """SHA-256 (hex, 16 chars) of a config dict in canonical JSON."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def weights_hash(state_dict: dict[str, torch.Tensor]) -> str:
    """SHA-256 (hex) over parameter names, shapes and bytes, in key order."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        t = state_dict[name].detach().cpu().contiguous()
        h.update(name.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def first_difference(a: Any, b: Any, prefix: str = "") -> str | None:
    """The dotted path of the first value that differs between two nested dicts."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            where = f"{prefix}.{key}" if prefix else str(key)
            if key not in a or key not in b:
                return where
            diff = first_difference(a[key], b[key], where)
            if diff:
                return diff
        return None
    return None if a == b else (prefix or "<root>")


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> None:
    """Write atomically; ``payload`` must hold ``config`` and ``model_state``."""
    path = Path(path)
    with writing(f"the checkpoint {path}", path):
        path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(payload)
    payload["format"] = FORMAT
    payload["config_hash"] = config_hash(payload["config"])
    payload["weights_hash"] = weights_hash(payload["model_state"])
    # Serialised in memory, then written by Python: torch's own file writer reports a full
    # disk as a RuntimeError without errno, which atomic_path could not tell from a bug.
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buffer.getbuffer())


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read and verify a checkpoint; any problem is one clear :class:`AlworkError`."""
    path = Path(path)
    if path.is_dir():
        raise AlworkError(f"{path}: a folder where a checkpoint should be")
    if not path.is_file():
        raise AlworkError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # a truncated or foreign file: say so, no torch traceback
        raise AlworkError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise AlworkError(f"{path}: not an alwork checkpoint")
    if weights_hash(payload["model_state"]) != payload["weights_hash"]:
        raise AlworkError(f"{path}: weights do not match their stored hash (corrupted file?)")
    return payload
