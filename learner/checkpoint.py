"""The learner's checkpoint: the Trainer's whole state (models, optimisers, replay, version) in one
local file, written atomically, with the replay's episodes in a folder beside it written once each.

`save` writes a temporary file in the same folder, fsyncs it and `os.replace`s it over the old one,
so a crash (or SIGKILL) mid-write leaves the previous checkpoint intact, never a torn file.

The replay (`state["replay"]`, `Replay.state_dict`: lists of episodes) is most of the state (~200 MB
on PAPYRUS) and changes by one episode a second. So each episode is its own `.npz` in
`<checkpoint>.episodes/`, named by its content's digest, written (and fsynced) only the first time a
checkpoint holds it; the checkpoint file names the episodes it holds. A save writes the new
episodes, then the checkpoint, then deletes the episode files no checkpoint names any more: at
every instant the file on disk names only episode files that are there. `load` checks each
episode's digest. A periodic save then writes a few MB instead of the whole replay.

Security: `load` uses `torch.load(path, weights_only=False)`, i.e. it UNPICKLES. That is acceptable
only because the file is the learner's OWN checkpoint, written by `save` on this machine, at a path
given on the learner's command line. Nothing received over the network is ever unpickled: weights
travel as named float32 arrays (`PolicyWeights`), decoded by `po4ao.common.transport.messages`. Never point
`--checkpoint` at a file someone else could have written. The episode files are plain arrays, read
with pickle refused.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

FORMAT = 4
"""Version of the checkpoint file layout (the wrapper around the Trainer's state_dict). 4: the
replay's episodes in `<checkpoint>.episodes/`, the file naming them (format 3 held them inline, and
is still read). 3: the policy
holds its modal filter as the thin factor Q (n_act x m), format 2's as the n_act x n_act matrix.
2: the replay keeps each row's plant frame and flag, and actions are the DM's (format 1 held the
actor's intent, no flags: such a replay cannot be told apart from one with held frames, so it is
refused)."""
READS = (3, FORMAT)
"""The formats `load` reads."""
EPISODE_KEYS = ("obs", "actions", "frames", "flags", "episode")
"""The arrays of one replay episode (`Replay.state_dict`), as its file holds them."""


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read or is not one of ours."""


def episode_dir(path: str | Path) -> Path:
    """The folder of a checkpoint's replay episodes: `<checkpoint>.episodes` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".episodes")


def save(path: str | Path, state: dict[str, Any], meta: dict[str, Any] | None = None) -> Path:
    """Write `state` (a Trainer.state_dict()) to `path` atomically; returns the path. The replay's
    episodes not in `<path>.episodes/` yet are written there first; those the checkpoint no longer
    names are deleted after it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    store = episode_dir(path)
    state, written = _externalise(state, store)
    payload = {"format": FORMAT, "saved_unix_s": time.time(), "meta": dict(meta or {}), "state": state}
    import torch  # here, not at the top: the supervisor names the files without importing torch

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(payload, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        for p in (Path(tmp), *written):  # this save's new files: no checkpoint names them
            p.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)  # make the rename itself durable
    _prune(store, _named(state))
    return path


def _externalise(state: dict[str, Any], store: Path) -> tuple[dict[str, Any], list[Path]]:
    """(state with each replay episode replaced by {"file": name}, the episode files written now)."""
    replay = state.get("replay")
    if not isinstance(replay, dict) or not any(isinstance(replay.get(k), list) for k in ("warmup", "policy")):
        return state, []
    out, written, present = dict(replay), [], set(os.listdir(store)) if store.is_dir() else set()
    try:
        for kind in ("warmup", "policy"):
            refs = []
            for e in replay.get(kind, []):
                name = f"{kind}-{int(e['episode'])}-{_digest(e)}.npz"
                if name not in present:
                    store.mkdir(exist_ok=True)
                    written.append(_write_episode(store / name, e))
                    present.add(name)
                refs.append({"file": name})
            out[kind] = refs
    except BaseException:
        for p in written:
            p.unlink(missing_ok=True)
        raise
    if written:
        _fsync_dir(store)
    return {**state, "replay": out}, written


def _digest(e: dict[str, Any]) -> str:
    h = hashlib.blake2b(digest_size=12)
    for k in EPISODE_KEYS:
        a = np.ascontiguousarray(e[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.reshape(-1).view(np.uint8).tobytes())
    return h.hexdigest()


def _write_episode(dest: Path, e: dict[str, Any]) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **{k: np.asarray(e[k]) for k in EPISODE_KEYS})  # type: ignore[arg-type]  # numpy types **kwds as allow_pickle
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, dest)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return dest


def _named(state: dict[str, Any]) -> set[str]:
    replay = state.get("replay")
    if not isinstance(replay, dict):
        return set()
    return {r["file"] for k in ("warmup", "policy") for r in replay.get(k, []) if isinstance(r, dict) and "file" in r}


def _prune(store: Path, keep: set[str]) -> None:
    """Delete the episode files (and leftover temporaries) the checkpoint just written does not name."""
    if not store.is_dir():
        return
    for name in os.listdir(store):
        if name not in keep:
            try:
                (store / name).unlink()
            except OSError as exc:  # the checkpoint stands; a stale file is only disk space
                log.warning("%s: not deleted (%s)", store / name, exc)
    if not keep:
        shutil.rmtree(store, ignore_errors=True)


def _fsync_dir(folder: Path) -> None:
    try:
        dfd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - some filesystems refuse fsync on a directory
        pass


def load(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a checkpoint written by `save`: (Trainer state_dict, meta), the replay's episodes read
    back from `<path>.episodes/` (each checked against the digest in its name).

    weights_only=False unpickles: ONLY for the learner's own local checkpoint file (see the module
    docstring); never for anything that came from the network or from another user.
    """
    import torch

    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)  # our own local file only
    except Exception as exc:  # noqa: BLE001 - torn, foreign or unreadable file
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(payload, dict) or "state" not in payload or not isinstance(payload.get("format"), int):
        raise CheckpointError(f"{path} is not a po4ao learner checkpoint (format {FORMAT})")
    if payload["format"] not in READS:
        raise CheckpointError(
            f"{path} is a format {payload['format']} learner checkpoint; this learner reads formats "
            f"{', '.join(map(str, READS))} only"
            + (" (format 1 replays have no frame flags, so held and dropped frames cannot be left out of training)"
               if payload["format"] == 1 else "")
            + ": move it away to start fresh (or run the po4ao version that wrote it)")
    state = payload["state"]
    if isinstance(state, dict) and _named(state):
        state = {**state, "replay": _read_episodes(state["replay"], episode_dir(path))}
    return state, payload.get("meta", {})


def _read_episodes(replay: dict[str, Any], store: Path) -> dict[str, Any]:
    out = dict(replay)
    for kind in ("warmup", "policy"):
        episodes = []
        for ref in replay.get(kind, []):
            f = store / ref["file"]
            try:
                with np.load(f, allow_pickle=False) as z:
                    e = {k: z[k] for k in EPISODE_KEYS}
            except (OSError, ValueError, KeyError) as exc:
                raise CheckpointError(f"replay episode {f} missing or unreadable ({exc}): the checkpoint cannot be "
                                      "resumed; move it and its .episodes folder away to start fresh") from exc
            e["episode"] = int(e["episode"])
            if not ref["file"].endswith(f"-{_digest(e)}.npz"):
                raise CheckpointError(f"replay episode {f} does not hold what the checkpoint saved (digest differs)")
            episodes.append(e)
        out[kind] = episodes
    return out
