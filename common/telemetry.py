"""Telemetry files: HDF5 (h5py), one dataset per quantity, units and the effective config as attributes.

AO people open these with h5py, MATLAB or HDFView, without our code. Rows are buffered in memory and
written in blocks, so appending costs microseconds; `close()` (or leaving the `with` block, or a
SIGTERM handled by the service) flushes what is buffered.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT = "po4ao-telemetry/1"
"""Value of the root attribute `format`."""


class Stream:
    """One appendable dataset of rows of a fixed shape."""

    def __init__(self, group: h5py.Group, name: str, shape: tuple[int, ...], dtype: Any, unit: str, doc: str, block: int):
        self.name = name
        self.shape = tuple(shape)
        self._dataset = group.create_dataset(
            name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype, chunks=(max(1, min(block, 4096)), *shape)
        )
        self._dataset.attrs["unit"] = unit
        self._dataset.attrs["doc"] = doc
        self._buffer = np.zeros((block, *shape), dtype=dtype)
        self._n = 0

    def append(self, row: Any) -> None:
        """Add one row (array of `shape`, or a scalar for shape ())."""
        self._buffer[self._n] = row
        self._n += 1
        if self._n == len(self._buffer):
            self.flush()

    def flush(self) -> None:
        if self._n:
            start = self._dataset.shape[0]
            self._dataset.resize(start + self._n, axis=0)
            self._dataset[start:] = self._buffer[: self._n]
            self._n = 0

    def __len__(self) -> int:
        return self._dataset.shape[0] + self._n


class TelemetryWriter:
    """An HDF5 telemetry file with named groups of streams (e.g. one group per controller)."""

    def __init__(self, path: str | Path, attrs: dict[str, Any] | None = None, block: int = 1000):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = h5py.File(self.path, "w")
        self._file.attrs["format"] = FORMAT
        for k, v in (attrs or {}).items():
            self._file.attrs[k] = v
        self._block = block
        self._streams: list[Stream] = []

    def group(self, name: str, attrs: dict[str, Any] | None = None) -> h5py.Group:
        g = self._file.require_group(name)
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
        return g

    def stream(self, group: str, name: str, shape: tuple[int, ...], dtype: Any, unit: str, doc: str) -> Stream:
        """Declare an appendable dataset `group/name`."""
        s = Stream(self.group(group), name, shape, dtype, unit, doc, self._block)
        self._streams.append(s)
        return s

    def write(self, group: str, name: str, data: np.ndarray, unit: str, doc: str) -> None:
        """Write a whole (non-streamed) dataset, e.g. the modal basis."""
        d = self.group(group).create_dataset(name, data=data)
        d.attrs["unit"] = unit
        d.attrs["doc"] = doc

    def flush(self) -> None:
        for s in self._streams:
            s.flush()
        self._file.flush()

    def close(self) -> None:
        if self._file.id.valid:
            self.flush()
            self._file.close()

    def __enter__(self) -> TelemetryWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read(path: str | Path) -> dict[str, Any]:
    """Load a telemetry file into nested dicts of numpy arrays (attributes under '_attrs')."""

    def load(g: h5py.Group) -> dict[str, Any]:
        out: dict[str, Any] = {"_attrs": dict(g.attrs)}
        for k, v in g.items():
            out[k] = load(v) if isinstance(v, h5py.Group) else v[()]
        return out

    with h5py.File(path, "r") as f:
        return load(f)
