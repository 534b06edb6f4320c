"""The two messages of every frame (Obs, Cmd) without per-frame allocation of dicts or arrays.

`FrameLayout` lays one message class's msgpack payload out once, with each value at a fixed
offset: ints always as 64-bit (0xcf, or 0xd3 where a field may be negative), floats as float64,
array data in place. `ObsWriter` / `CmdWriter` write a frame's values into that preallocated
buffer; `FrameReader` reads a payload whose bytes match a layout into arrays it owns.

Same wire format as `messages.encode` / `decode` (docs/protocol.md): any msgpack reader reads these
payloads. The reader takes its fast path only for a payload whose every byte outside the value
slots equals a layout's (keys in the wire order, the expected loop, schema, version, array headers
with `n_act`), and then checks each value as the field's rule does (range, finite, the class's
`check`); anything else (another writer's int widths, another key order, a malformed or hostile
payload) goes to `messages.decode`, which accepts or rejects it with its reason. So the rules are
exactly the generic codec's; the reader learns the layout of a sender from its first valid
payload (at most MAX_LAYOUTS of them).
"""

from __future__ import annotations

import collections
import struct
import time
from typing import Any

import msgpack
import numpy as np

from po4ao.common.transport.messages import (
    APPLIED_SOURCES,
    CHECKS,
    KEYS,
    MAX_BYTES,
    VERSION,
    Cmd,
    Message,
    MessageError,
    Obs,
    decode,
    wire_fields,
)
from po4ao.common.transport.wire import Array, Bool, Float, Int, Str

MAX_LAYOUTS = 16
"""Most sender layouts a reader keeps (one per sender session and string values) [-]."""

_U64, _I64, _F64 = struct.Struct(">Q"), struct.Struct(">q"), struct.Struct(">d")
_MAX_INT = 2**63 - 1
_F4 = np.dtype("<f4")


class FrameLayout:
    """The payload of one message class for fixed strings (loop, session, the class's str fields)
    and `n_act`-long float32 arrays, with the offset of each value ('slots')."""

    def __init__(self, cls: type[Message], *, loop: str, session: str, strs: dict[str, str], n_act: int) -> None:
        self.key: tuple = ()
        """The reader's key for it: (payload length, strings)."""
        buf = bytearray()
        self.slots: list[tuple[str, str, int, Any]] = []
        """(field, kind 'i' int, 'f' float, 'b' bool, 'a' array, 's' session; byte offset; rule)."""
        fields = wire_fields(cls)
        buf += _map_header(len(fields) + 2)
        buf += msgpack.packb("schema") + msgpack.packb(cls.SCHEMA) + msgpack.packb("version") + msgpack.packb(VERSION)
        for key, rule in fields.items():
            buf += msgpack.packb(key)
            if key == "loop":
                buf += msgpack.packb(loop)
            elif key == "session":
                raw = session.encode()
                buf += msgpack.packb(session)[:-len(raw) or None]
                self.slots.append((key, "s", len(buf), len(raw)))
                buf += raw
            elif isinstance(rule, Str):
                buf += msgpack.packb(strs[key])
            elif isinstance(rule, Int):
                buf.append(0xCF if rule.lo >= 0 else 0xD3)
                self.slots.append((key, "i", len(buf), rule))
                buf += bytes(8)
            elif isinstance(rule, Float):
                buf.append(0xCB)
                self.slots.append((key, "f", len(buf), rule))
                buf += bytes(8)
            elif isinstance(rule, Bool):
                self.slots.append((key, "b", len(buf), rule))
                buf.append(0xC2)
            elif isinstance(rule, Array) and rule.dtype == _F4 and rule.ndim == 1:
                data = bytes(4 * n_act)
                buf += msgpack.packb({"dtype": _F4.str, "shape": [n_act], "data": data}, use_bin_type=True)[:-len(data) or None]
                self.slots.append((key, "a", len(buf), rule))
                buf += data
            else:
                raise TypeError(f"{cls.__name__}.{key}: no fixed layout for {type(rule).__name__}")
        self.buf = buf
        self.n_act = n_act
        self.strs = dict(strs)
        ends = [off + _width(kind, extra, n_act) for _, kind, off, extra in self.slots]
        starts = [0] + ends
        stops = [off for _, _, off, _ in self.slots] + [len(buf)]
        # the bytes between the slots (keys, markers, headers, fixed strings): what a matching payload repeats
        self.skeleton = tuple((a, b, bytes(buf[a:b])) for a, b in zip(starts, stops) if b > a)

    def matches(self, payload: bytes) -> bool:
        """Whether every byte of `payload` outside the value slots is this layout's."""
        if len(payload) != len(self.buf):
            return False
        for a, b, want in self.skeleton:
            if payload[a:b] != want:
                return False
        return True


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")


def _width(kind: str, extra: Any, n_act: int) -> int:
    return {"i": 8, "f": 8, "b": 1, "a": 4 * n_act}.get(kind, extra if kind == "s" else 0)


def _finite(a: np.ndarray, ok: np.ndarray) -> bool:
    np.isfinite(a, out=ok)
    return bool(ok.all())


class _Writer:
    """Fills a layout's slots in place; one buffer per set of string values (built on first use)."""

    cls: type = Message
    str_fields: tuple[str, ...] = ()

    def __init__(self, *, loop: str, session: str, n_act: int) -> None:
        # the strings are checked once, as `encode` would check them every time
        from po4ao.common.transport.messages import _loop_error

        if (err := _loop_error(loop)) is not None:
            raise MessageError(f"{self.cls.__name__}.loop: {err}", reason="loop")
        Str().enc(session, f"{self.cls.__name__}.session")
        self.loop, self.session, self.n_act = loop, session, n_act
        self._layouts: dict[tuple, tuple[bytearray, dict[str, int], dict[str, np.ndarray]]] = {}
        self._ok = np.empty(n_act, bool)

    def _layout(self, strs: tuple) -> tuple[bytearray, dict[str, int], dict[str, np.ndarray]]:
        got = self._layouts.get(strs)
        if got is None:
            for name, v in zip(self.str_fields, strs):
                Str().enc(v, f"{self.cls.__name__}.{name}")
            lay = FrameLayout(self.cls, loop=self.loop, session=self.session, strs=dict(zip(self.str_fields, strs)), n_act=self.n_act)
            offs = {key: off for key, kind, off, _ in lay.slots}
            views = {key: np.frombuffer(lay.buf, _F4, self.n_act, off) for key, kind, off, _ in lay.slots if kind == "a"}
            got = self._layouts[strs] = (lay.buf, offs, views)
        return got

    def _int(self, buf: bytearray, off: int, v: Any, lo: int, where: str) -> None:
        if type(v) is not int or not lo <= v <= _MAX_INT:
            v = Int(lo).enc(v, where)  # numpy ints converted; bools, floats and out-of-range refused
        (_U64 if lo >= 0 else _I64).pack_into(buf, off, v)

    def _array(self, view: np.ndarray, v: Any, where: str) -> None:
        if not isinstance(v, np.ndarray) or v.shape != view.shape or v.dtype.kind != "f":
            Array("<f4", "n_act").enc(v, where)  # raises for a wrong type, dtype or rank
            raise MessageError(f"{where}: expected shape ({self.n_act},), got {v.shape}", reason="shape")
        with np.errstate(over="ignore", invalid="ignore"):  # a float64 beyond float32 becomes inf: refused below
            np.copyto(view, v, casting="same_kind")
        if not _finite(view, self._ok):
            raise MessageError(f"{where}: non-finite values ({self.n_act - int(np.count_nonzero(self._ok))} of {self.n_act})",
                               reason="nonfinite")


class CmdWriter(_Writer):
    """Cmd payloads of one actor session, written into a preallocated buffer per `controller`."""

    cls, str_fields = Cmd, ("controller",)

    def encode(self, seq: int, frame: int, command: np.ndarray, policy_version: int, controller: str,
               t_ns: int | None = None) -> bytearray:
        """The Cmd's payload (the writer's buffer: publish it before the next call). `command` may
        be of any float dtype (written as float32; `messages.encode` wants float32 itself); raises
        MessageError as `messages.encode` would otherwise (a non-finite command: 'nonfinite')."""
        buf, off, views = self._layout((controller,))
        self._array(views["command"], command, "Cmd.command")
        self._int(buf, off["seq"], seq, 0, "Cmd.seq")
        self._int(buf, off["t_ns"], time.time_ns() if t_ns is None else t_ns, 0, "Cmd.t_ns")
        self._int(buf, off["frame"], frame, 0, "Cmd.frame")
        self._int(buf, off["policy_version"], policy_version, 0, "Cmd.policy_version")
        return buf


class ObsWriter(_Writer):
    """Obs payloads of one plant session, written into a preallocated buffer per `applied_source`."""

    cls, str_fields = Obs, ("applied_source",)

    def encode(self, seq: int, t_ns: int, frame: int, obs: np.ndarray, residual_nm: float, safe_mode: bool,
               applied_command: np.ndarray, applied_source: str, applied_frame: int) -> bytearray:
        """The Obs's payload (the writer's buffer: publish it before the next call); the arrays may
        be of any float dtype (written as float32). Raises MessageError as `messages.encode` would
        otherwise."""
        if applied_source not in APPLIED_SOURCES:
            raise MessageError(f"Obs.applied_source: {applied_source!r} is not one of {', '.join(APPLIED_SOURCES)}", reason="field")
        buf, off, views = self._layout((applied_source,))
        self._array(views["obs"], obs, "Obs.obs")
        self._array(views["applied_command"], applied_command, "Obs.applied_command")
        self._int(buf, off["seq"], seq, 0, "Obs.seq")
        self._int(buf, off["t_ns"], t_ns, 0, "Obs.t_ns")
        self._int(buf, off["frame"], frame, 0, "Obs.frame")
        self._int(buf, off["applied_frame"], applied_frame, -1, "Obs.applied_frame")
        if applied_frame >= frame:
            raise MessageError(f"Obs.applied_frame: {applied_frame} is not before frame {frame}", reason="field")
        _F64.pack_into(buf, off["residual_nm"], Float().enc(residual_nm, "Obs.residual_nm"))
        buf[off["safe_mode"]] = 0xC3 if Bool().enc(safe_mode, "Obs.safe_mode") else 0xC2
        return buf


class FrameReader:
    """Obs or Cmd payloads of one loop into arrays this reader owns, validated exactly as
    `messages.decode(payload, cls, loop=loop, n_act=n_act)` (the module docstring).

    `decode` returns the reader's own message object, arrays included (read-only views on the
    reader's buffers): it is overwritten by the next call, so a caller that keeps a frame copies it.
    `fast` / `slow` count the payloads read by a layout and by the generic decoder."""

    def __init__(self, cls: type, *, loop: str, n_act: int, max_bytes: int = MAX_BYTES) -> None:
        if cls not in (Obs, Cmd):
            raise TypeError(f"FrameReader reads Obs or Cmd, not {cls!r}")
        self.cls, self.loop, self.n_act, self.max_bytes = cls, loop, n_act, max_bytes
        self._str_fields = tuple(k for k, r in wire_fields(cls).items() if isinstance(r, Str) and k not in ("loop", "session"))
        self._known: collections.OrderedDict[tuple, FrameLayout] = collections.OrderedDict()
        """Learned layouts by (length, strings), least recently used first."""
        self._layouts: dict[int, list[FrameLayout]] = {}
        """The same, by payload length (what `decode` looks up)."""
        self._unlearnable: collections.OrderedDict[tuple, None] = collections.OrderedDict()
        """Senders whose payloads follow no layout (e.g. the generic encoder): not tried again."""
        arrays = [k for k, r in wire_fields(cls).items() if isinstance(r, Array)]
        self._joint = np.zeros((len(arrays), n_act), _F4)
        """Every array field's buffer, one row each: one finiteness check for all of them."""
        self._joint_ok = np.empty(self._joint.shape, bool)
        self._bufs = dict(zip(arrays, self._joint))
        self._ro = {}
        for k, b in self._bufs.items():
            ro = b.view()
            ro.flags.writeable = False
            self._ro[k] = ro
        self._msg: Message | None = None
        self.fast = 0
        self.slow = 0

    def decode(self, payload: bytes) -> Any:
        """The message in `payload`, or MessageError with its reason (as `messages.decode`)."""
        for lay in self._layouts.get(len(payload), ()) if len(payload) <= self.max_bytes else ():
            if lay.matches(payload) and (msg := self._read(lay, payload)) is not None:
                self.fast += 1
                self._known.move_to_end(lay.key)
                return msg
        msg = decode(payload, self.cls, loop=self.loop, n_act=self.n_act, max_bytes=self.max_bytes)
        self.slow += 1
        self._learn(msg, payload)
        return msg

    def _read(self, lay: FrameLayout, payload: bytes) -> Any:
        """The values of a payload that matches `lay`, checked; None when one breaks a rule (the
        generic decoder then says which)."""
        d = self._target(lay)
        for key, kind, off, rule in lay.slots:
            if kind == "i":
                v = (_U64 if rule.lo >= 0 else _I64).unpack_from(payload, off)[0]
                if not rule.lo <= v <= _MAX_INT:
                    return None
            elif kind == "a":
                np.copyto(self._bufs[key], np.frombuffer(payload, _F4, self.n_act, off))
                continue
            elif kind == "f":
                v = _F64.unpack_from(payload, off)[0]
                if not (v - v == 0.0) or (rule.positive and v <= 0):  # NaN or Inf, or not > 0
                    return None
            elif kind == "b":
                m = payload[off]
                if m not in (0xC2, 0xC3):
                    return None
                v = m == 0xC3
            else:  # the session string
                try:
                    v = payload[off:off + rule].decode()
                except UnicodeDecodeError:
                    return None
            d[key] = v
        if not _finite(self._joint, self._joint_ok):
            return None
        try:
            CHECKS[self.cls](d, self.n_act)
        except MessageError:
            return None
        return self._msg

    def _target(self, lay: FrameLayout) -> dict:
        """The reused message's field dict, with this layout's strings and the reader's arrays."""
        if self._msg is None:
            msg = self.cls.__new__(self.cls)
            msg.__dict__.update(loop=self.loop, **self._ro)
            self._msg = msg
        d = self._msg.__dict__
        d.update(lay.strs)
        return d

    def _learn(self, msg: Any, payload: bytes) -> None:
        """Keep the layout of a valid payload's sender when its bytes follow one (this module's
        writers); at most MAX_LAYOUTS, the least recently used one evicted (so that senders the
        caller then refuses cannot crowd out the loop's own). A sender whose bytes follow no layout
        is remembered, so that its frames cost one generic decode, not a layout built each time."""
        if len(payload) > 1 << 20:
            return
        strs = {k: getattr(msg, k) for k in self._str_fields}
        key = (len(payload), tuple(strs.values()))  # the session is a slot: one layout per length
        if key in self._known or key in self._unlearnable:
            return
        try:
            lay = FrameLayout(self.cls, loop=self.loop, session=msg.session, strs=strs, n_act=self.n_act)
        except (TypeError, ValueError):
            lay = None
        if lay is None or not lay.matches(payload):
            self._unlearnable[key] = None
            if len(self._unlearnable) > 4 * MAX_LAYOUTS:
                self._unlearnable.popitem(last=False)
            return
        lay.key = key
        self._known[key] = lay
        if len(self._known) > MAX_LAYOUTS:
            self._known.popitem(last=False)
        self._layouts = {}
        for known in self._known.values():
            self._layouts.setdefault(known.key[0], []).append(known)

    @property
    def n_layouts(self) -> int:
        """Layouts learned and kept [-]."""
        return len(self._known)


assert all(set(KEYS[c]) == {"schema", "version"} | set(wire_fields(c)) for c in (Obs, Cmd))

__all__ = ["CmdWriter", "FrameLayout", "FrameReader", "MAX_LAYOUTS", "ObsWriter"]
