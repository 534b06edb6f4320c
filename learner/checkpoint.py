"""The learner's checkpoint: the Trainer's whole state (models, optimisers, replay, version) in one
local file, written atomically.

`save` writes a temporary file in the same folder, fsyncs it and `os.replace`s it over the old one,
so a crash (or SIGKILL) mid-write leaves the previous checkpoint intact, never a torn file.

Security: `load` uses `torch.load(path, weights_only=False)`, i.e. it UNPICKLES. That is acceptable
only because the file is the learner's OWN checkpoint, written by `save` on this machine, at a path
given on the learner's command line. Nothing received over the network is ever unpickled: weights
travel as named float32 arrays (`PolicyWeights`), decoded by `po4ao.common.transport.messages`. Never point
`--checkpoint` at a file someone else could have written.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

log = logging.getLogger(__name__)

FORMAT = 3
"""Version of the checkpoint file layout (the wrapper around the Trainer's state_dict). 3: the policy
holds its modal filter as the thin factor Q (n_act x m), format 2's as the n_act x n_act matrix.
2: the replay keeps each row's plant frame and flag, and actions are the DM's (format 1 held the
actor's intent, no flags: such a replay cannot be told apart from one with held frames, so it is
refused)."""


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read or is not one of ours."""


def save(path: str | Path, state: dict[str, Any], meta: dict[str, Any] | None = None) -> Path:
    """Write `state` (a Trainer.state_dict()) to `path` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "saved_unix_s": time.time(), "meta": dict(meta or {}), "state": state}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on a directory
        pass
    return path


def load(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a checkpoint written by `save`: (Trainer state_dict, meta).

    weights_only=False unpickles: ONLY for the learner's own local checkpoint file (see the module
    docstring); never for anything that came from the network or from another user.
    """
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)  # our own local file only
    except Exception as exc:  # noqa: BLE001 - torn, foreign or unreadable file
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(payload, dict) or "state" not in payload or not isinstance(payload.get("format"), int):
        raise CheckpointError(f"{path} is not a po4ao learner checkpoint (format {FORMAT})")
    if payload["format"] != FORMAT:
        raise CheckpointError(
            f"{path} is a format {payload['format']} learner checkpoint; this learner reads format {FORMAT} only"
            + (" (format 1 replays have no frame flags, so held and dropped frames cannot be left out of training)"
               if payload["format"] == 1 else "")
            + ": move it away to start fresh (or run the po4ao version that wrote it)")
    return payload["state"], payload.get("meta", {})
