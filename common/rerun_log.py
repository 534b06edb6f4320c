"""Live inspection with rerun: the one module that imports rerun-sdk.

Every service takes `--rerun off|spawn|serve|connect URL|save PATH` (`add_rerun_args`), plus
`--rerun-id` (the recording id: services of one loop that share it log into one recording; default
the loop name) and `--rerun-root` (an entity-path prefix, e.g. the controller of a `po4ao run`
phase). A `Recorder` is the service's own `RecordingStream` (never rerun's global one); when off,
every call returns at once.

Cost rules (measured with rerun-sdk 0.41 on a 2-vCPU Xeon: ~20 us a scalar log, 70-160 us a 17x17
image, more from a background thread): nothing is logged per frame.
Per-frame values go into a preallocated `ColumnBuffer` (a few array stores) and leave as columns
(`send_columns`) every few hundred frames; images are decimated. The actor sends its columns from a
background thread, between episodes.

Timelines: `frame` (the plant's frame number; the learner uses the newest frame it has trained on)
and `wall_time`.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("po4ao.rerun")

APPLICATION_ID = "po4ao"
MODES = ("off", "spawn", "serve", "connect", "save")
"""Values of --rerun (connect takes a URL, save a PATH)."""


@dataclass
class RerunTarget:
    """Where a service's recording goes."""

    mode: str = "off"
    """off, spawn (start a viewer), serve (a gRPC server in this process), connect (URL), save (PATH)."""
    arg: str | None = None
    """The URL for connect (e.g. rerun+http://127.0.0.1:9876/proxy), the .rrd path for save."""
    recording_id: str | None = None
    """Recording id: processes that share it log into one recording."""
    root: str = ""
    """Entity-path prefix, e.g. 'po4ao' for the PO4AO phase of a `po4ao run`."""

    @property
    def path(self) -> Path:
        """The .rrd file of a save target."""
        if self.arg is None:
            raise ValueError(f"rerun target {self.mode!r} has no path")
        return Path(self.arg)

    def argv(self) -> list[str]:
        """The command-line arguments that describe this target (for a child process)."""
        if self.mode == "off":
            return []
        out = ["--rerun", self.mode, *([self.arg] if self.arg else [])]
        if self.recording_id:
            out += ["--rerun-id", self.recording_id]
        if self.root:
            out += ["--rerun-root", self.root]
        return out


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("rerun", "live inspection (rerun viewer); nothing is logged per frame on the loop's path")
    g.add_argument("--rerun", nargs="+", default=["off"], metavar="MODE",
                   help="off (default) | spawn | serve | connect URL | save PATH.rrd")
    g.add_argument("--rerun-id", default=None, metavar="ID",
                   help="recording id shared by the services of one loop (default: the loop name)")
    g.add_argument("--rerun-root", default="", metavar="PATH", help="entity-path prefix (default: none)")


def parse_target(values: Sequence[str], recording_id: str | None, root: str = "") -> RerunTarget:
    """The target of `--rerun MODE [ARG]`; raises ValueError with what is wrong."""
    mode, *rest = list(values) or ["off"]
    if mode not in MODES:
        raise ValueError(f"--rerun: unknown mode {mode!r}; expected one of {', '.join(MODES)}")
    needs = {"connect": "URL", "save": "PATH"}.get(mode)
    if needs and len(rest) != 1:
        raise ValueError(f"--rerun {mode} takes one {needs}")
    if not needs and rest:
        raise ValueError(f"--rerun {mode} takes no argument (got {' '.join(rest)})")
    return RerunTarget(mode, rest[0] if rest else None, recording_id, root.strip("/"))


def target_from_args(args: argparse.Namespace, default_id: str) -> RerunTarget:
    return parse_target(args.rerun, args.rerun_id or default_id, args.rerun_root)


class ColumnBuffer:
    """Per-frame values in preallocated arrays, sent as columns when full or flushed."""

    def __init__(self, names: Sequence[str], capacity: int):
        self.names = tuple(names)
        self.frame = np.zeros(capacity, np.int64)
        self.wall_ns = np.zeros(capacity, np.int64)
        self.values = np.zeros((capacity, len(self.names)))
        self.n = 0

    @property
    def full(self) -> bool:
        return self.n == len(self.frame)

    def add(self, frame: int, wall_ns: int, *values: float) -> None:
        i = self.n
        self.frame[i] = frame
        self.wall_ns[i] = wall_ns
        self.values[i] = values
        self.n = i + 1

    def take(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(frames, wall_ns, values (n, k)) copies of what is buffered; empties the buffer."""
        n, self.n = self.n, 0
        return self.frame[:n].copy(), self.wall_ns[:n].copy(), self.values[:n].copy()


class Recorder:
    """One service's recording stream (disabled: every call is a no-op)."""

    def __init__(self, service: str, target: RerunTarget | None, blueprint_roots: Iterable[str] = ("",)):
        self.service = service
        self.target = target or RerunTarget()
        self.enabled = self.target.mode != "off"
        self.url: str | None = None
        self._rec: Any = None  # a rerun.RecordingStream once enabled (rerun is imported only then)
        if not self.enabled:
            return
        import rerun as rr

        t = self.target
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=t.recording_id)
        bp = blueprint(list(blueprint_roots) if t.root == "" else [t.root])
        if t.mode == "save":
            t.path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(t.path, default_blueprint=bp)
        elif t.mode == "spawn":
            rec.spawn(default_blueprint=bp)
        elif t.mode == "serve":
            self.url = rec.serve_grpc(default_blueprint=bp)
            log.info("rerun: serving the recording at %s", self.url)
        else:
            rec.connect_grpc(t.arg, default_blueprint=bp)
        self._rec = rec
        log.info("rerun: %s recording %s (%s%s)", service, t.recording_id, t.mode, f" {t.arg}" if t.arg else "")

    def entity(self, name: str) -> str:
        root = f"{self.target.root}/" if self.target.root else ""
        return f"{root}{self.service}/{name}"

    def columns(self, frames: np.ndarray, wall_ns: np.ndarray, names: Sequence[str], values: np.ndarray) -> None:
        """Scalars `values[:, k]` of entity `names[k]` at `frames` (one send per entity)."""
        if not self.enabled or len(frames) == 0:
            return
        import rerun as rr

        index = [rr.TimeColumn("frame", sequence=frames), rr.TimeColumn("wall_time", timestamp=wall_ns.astype("datetime64[ns]"))]
        for k, name in enumerate(names):
            self._rec.send_columns(self.entity(name), indexes=index, columns=rr.Scalars.columns(scalars=values[:, k]))

    def send(self, buffer: ColumnBuffer) -> None:
        frames, wall, values = buffer.take()
        self.columns(frames, wall, buffer.names, values)

    def image(self, name: str, frame: int, wall_ns: int, image: np.ndarray) -> None:
        """A 2-D float image (grey levels over its own range)."""
        if not self.enabled:
            return
        import rerun as rr

        self._set_time(frame, wall_ns)
        self._rec.log(self.entity(name), rr.Image(np.ascontiguousarray(image, dtype=np.float32)))

    def scalar(self, name: str, frame: int, wall_ns: int, value: float) -> None:
        if not self.enabled:
            return
        import rerun as rr

        self._set_time(frame, wall_ns)
        self._rec.log(self.entity(name), rr.Scalars(float(value)))

    def text(self, name: str, frame: int, wall_ns: int, message: str) -> None:
        if not self.enabled:
            return
        import rerun as rr

        self._set_time(frame, wall_ns)
        self._rec.log(self.entity(name), rr.TextLog(message))

    def _set_time(self, frame: int, wall_ns: int) -> None:
        self._rec.set_time("frame", sequence=int(frame))
        self._rec.set_time("wall_time", timestamp=np.datetime64(int(wall_ns), "ns"))

    def close(self) -> None:
        """Flush and end the recording (the .rrd footer is written)."""
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


VIEWER_URL = "rerun+http://127.0.0.1:{port}/proxy"
"""gRPC URL of a viewer spawned on `port` (rerun's default 9876)."""


class Fleet:
    """Where a supervisor (`po4ao run`, `po4ao up`) sends its services' recordings.

    `save PATH`: each service saves its own .rrd beside PATH (in PATH's folder, `rerun/`), and
    `finish()` merges them into PATH; `spawn`: a viewer is started here and the services connect to
    it; `serve`: this process serves the recording over gRPC (alive as long as it runs) and the
    services connect to it; `connect URL`: the services connect to URL.
    """

    def __init__(self, target: RerunTarget, roots: Sequence[str] = ("",)):
        self.target = target
        self.parts: list[Path] = []
        self._server: Recorder | None = None
        self.url: str | None = None
        if target.mode == "spawn":
            import rerun as rr

            rr.spawn(connect=False, default_blueprint=blueprint(list(roots)))
            self.url = VIEWER_URL.format(port=9876)
        elif target.mode == "serve":
            self._server = Recorder("supervisor", target, roots)
            self.url = self._server.url
        elif target.mode == "connect":
            self.url = target.arg

    def argv(self, service: str, root: str) -> list[str]:
        """--rerun arguments for one service process."""
        t = self.target
        if t.mode == "off":
            return []
        if t.mode == "save":
            part = t.path.parent / "rerun" / f"{service}{'-' + root if root else ''}.rrd"
            self.parts.append(part)
            sink = ["save", str(part)]
        else:
            sink = ["connect", str(self.url)]
        return RerunTarget(sink[0], sink[1], t.recording_id, root).argv()

    def finish(self) -> Path | None:
        """Merge the saved parts into the target .rrd (save mode); returns its path."""
        if self.target.mode != "save":
            return None
        parts = [p for p in self.parts if p.is_file()]
        if not parts:
            return None
        n = merge(parts, self.target.path, self.target.recording_id or "po4ao")
        log.info("rerun: %d chunks from %d services merged into %s", n, len(parts), self.target.arg)
        return self.target.path

    def close(self) -> None:
        if self._server is not None:
            self._server.close()


def blueprint(roots: Sequence[str]):
    """The viewer's layout: timing, residuals, images and PSFs, learning; one column per root."""
    import rerun.blueprint as rrb

    def under(root: str, path: str) -> str:
        return f"/{root}/{path}" if root else f"/{path}"

    def column(root: str):
        title = f"{root}: " if root else ""
        return rrb.Vertical(
            rrb.TimeSeriesView(name=f"{title}timing [us]", origin=under(root, "actor"),
                               contents=["+ $origin/latency_us", "+ $origin/jitter_us"]),
            rrb.TimeSeriesView(name=f"{title}residual [nm rms]", origin=under(root, "plant"),
                               contents=["+ $origin/residual_nm"]),
            rrb.Horizontal(
                rrb.Spatial2DView(name=f"{title}residual phase [nm]", origin=under(root, "plant/residual_map")),
                rrb.Spatial2DView(name=f"{title}DM command", origin=under(root, "plant/dm_command")),
                rrb.Spatial2DView(name=f"{title}WFS", origin=under(root, "plant/wfs")),
                rrb.Spatial2DView(name=f"{title}long-exposure PSF (log10)", origin=under(root, "plant/psf_long")),
            ),
            rrb.TimeSeriesView(name=f"{title}learning", origin=under(root, "learner"),
                               contents=["+ $origin/dynamics_loss", "+ $origin/policy_loss"]),
        )

    return rrb.Blueprint(rrb.Horizontal(*(column(r) for r in roots)), collapse_panels=True)


def merge(inputs: Sequence[Path], output: Path, recording_id: str) -> int:
    """Merge the recordings saved by several processes into one .rrd; returns the chunks written."""
    from rerun.chunk import ChunkStore, RrdReader

    chunks: list[Any] = []
    for p in inputs:
        chunks.extend(RrdReader(str(p)).stream().collect().stream())
    ChunkStore.from_chunks(chunks).write_rrd(str(output), application_id=APPLICATION_ID, recording_id=recording_id)
    return len(chunks)


def entity_rows(path: Path) -> dict[str, int]:
    """Rows (logged values) per entity path in an .rrd (its first recording), static chunks apart."""
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(str(path)).stream().collect().stream():
        if chunk.is_static:
            continue
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    return rows


__all__ = ["APPLICATION_ID", "MODES", "ColumnBuffer", "Fleet", "Recorder", "RerunTarget", "add_rerun_args", "blueprint",
           "entity_rows", "merge", "parse_target", "target_from_args"]
