"""Bus messages and their msgpack codec (docs/protocol.md lists every key and message).

Every message is a msgpack map with the envelope ``schema`` ("po4ao.<Class>"), ``version`` (int),
``loop`` (str), ``seq`` (int >= 0, the sender's sequence number) and ``t_ns`` (int, the sender's
``time.time_ns()``), plus the fields of its class. Arrays travel as self-describing maps
``{"dtype": "<f4", "shape": [...], "data": <raw little-endian bytes, C order>}`` so any msgpack
client can read them. Nothing is ever pickled or unpickled: a pickle from the network runs
arbitrary code.

`encode` checks a message before it leaves (types, dtypes, ranks, finite values) and `decode`
checks everything a hostile or out-of-date sender could get wrong, raising `MessageError` with a
`reason` the services count rejections by. Stateful checks (frame ordering, duplicate seq) are the
receiving service's job.

Decoded arrays are read-only views on the received bytes (``flags.writeable`` is False): copy one
(``arr.copy()``, ``torch.tensor(arr)``) before changing it in place.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from po4ao.common.transport.keys import MAX_LOOP_LEN, SERVICES, check_loop

VERSION = 1
"""The message version this build writes (and the only one it reads)."""
MAX_BYTES = 256 * 2**20
"""Default largest payload `decode` accepts [bytes]."""
MAX_REPLAY_FRAMES = 100_000
"""Most frames in one ReplayChunk [frames]."""
MAX_POLICY_ELEMENTS = 50_000_000
"""Most float32 elements, all tensors together, in one PolicyWeights [-]."""
MAX_NDIM = 8
"""Most dimensions of one array [-]."""
MAX_NESTING = 16
"""Deepest nesting of lists/maps in PolicyWeights.arch [-]."""
REASONS = ("msgpack", "schema", "version", "loop", "field", "type", "shape", "dtype", "nonfinite", "size")
"""Every value of MessageError.reason."""

_MAX_INT = 2**63 - 1
_F4 = np.dtype("<f4")
_B1 = np.dtype("|b1")


class MessageError(ValueError):
    """A message that cannot be encoded or must not be accepted; the text says exactly what is wrong.

    `reason` is one of REASONS: 'msgpack' (not a msgpack map), 'schema', 'version', 'loop',
    'field' (missing, unknown or out-of-range field), 'type', 'shape', 'dtype', 'nonfinite' (NaN or
    Inf), 'size' (payload, array data or element count over a limit or not matching its shape).
    """

    def __init__(self, text: str, *, reason: str) -> None:
        assert reason in REASONS, reason
        super().__init__(text)
        self.reason = reason


# ---------------------------------------------------------------------------------------------
# Messages.


@dataclass(kw_only=True, eq=False)
class Message:
    """Envelope fields shared by every message (construct messages with keyword arguments)."""

    SCHEMA: ClassVar[str] = ""

    loop: str
    """Loop name (the <loop> of po4ao/<loop>/...)."""
    session: str = ""
    """Sender's Zenoh session id, as its liveliness token names it (lowercase hex; '' when it holds none).
    Receivers that act only on a token holder's messages (the plant on Cmd, the actor on Obs) check it."""
    seq: int = 0
    """Sender's sequence number on this key, from 0 [-]."""
    t_ns: int = field(default_factory=time.time_ns)
    """Sender's wall clock when the message was made (time.time_ns()) [ns]."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.SCHEMA = f"po4ao.{cls.__name__}"


@dataclass(kw_only=True, eq=False)
class Obs(Message):
    """Plant -> actor, once per frame: the reconstructed residual."""

    frame: int
    """Plant frame number t [frames]."""
    obs: np.ndarray
    """o_t = C (s_t - s_ref), the residual in DM-command space, float32 (n_act,) [DM command units]."""
    residual_nm: float
    """True residual wavefront rms over the pupil, for monitoring only (never for control) [nm]."""
    safe_mode: bool
    """True when the plant's internal integrator drives the DM (no actor command in time)."""


@dataclass(kw_only=True, eq=False)
class Cmd(Message):
    """Actor -> plant, once per frame: the full DM command answering one Obs."""

    frame: int
    """The Obs frame this command answers [frames]."""
    command: np.ndarray
    """Full DM command v_t, float32 (n_act,), finite; the plant clamps to |v| <= 1 [DM command units]."""
    policy_version: int
    """Version of the policy that made it (0: no policy) [-]."""
    controller: str
    """Control law that made it, e.g. 'integrator', 'po4ao'."""


@dataclass(kw_only=True, eq=False)
class ReplayChunk(Message):
    """Actor -> learner, once per episode: the episode's observations and actions."""

    episode: int
    """Episode number [-]."""
    first_frame: int
    """Plant frame of row 0 [frames]."""
    obs: np.ndarray
    """Observations o_t, float32 (T, n_act), 1 <= T <= MAX_REPLAY_FRAMES [DM command units]."""
    actions: np.ndarray
    """Actions a_t (v_t = leak v_(t-1) + a_t), float32 (T, n_act) [DM command units]."""
    warmup: bool
    """True for a warm-up episode (integrator plus exploration noise)."""
    policy_version: int
    """Policy version that ran the episode (0: integrator only) [-]."""


@dataclass(kw_only=True, eq=False)
class PolicyWeights(Message):
    """Learner -> actor, once per training cycle (and the reply of learner/policy/latest)."""

    policy_version: int
    """Policy version, from 1, increasing [-] (not `version`: that wire key is the message format's)."""
    arch: dict
    """Architecture config: str keys; values str, int, float, bool, None, or lists/maps of them."""
    tensors: dict
    """Named parameters: non-empty str name -> finite float32 array (state_dict layout)."""


@dataclass(kw_only=True, eq=False)
class Status(Message):
    """Any service -> monitors, about once a second."""

    service: str
    """Sender: 'plant', 'actor' or 'learner'."""
    state: str
    """Service state, e.g. 'starting', 'running', 'safe_mode', 'stopping'."""
    counters: dict
    """Named finite counters and gauges (str -> int or float), units in the name (e.g. 'latency_us_p99')."""
    message: str
    """Human-readable note ('' when none)."""


@dataclass(kw_only=True, eq=False)
class Calibration(Message):
    """Reply of the plant's calibration queryable."""

    mask: np.ndarray
    """Valid actuators on the DM grid, bool (n_across, n_across); mask.sum() == n_act."""
    modal_basis: np.ndarray
    """KL modes in DM command space, float32 (n_act, n_modes) [DM command units]."""
    n_controlled: int
    """Controlled modes: the first n_controlled columns of modal_basis [-]."""
    command_matrix: np.ndarray
    """Reconstructor C: slopes -> DM command, float32 (n_act, n_slopes) [DM command units / slope unit]."""
    loop_hz: float
    """Loop (frame) rate [Hz]."""
    delay_frames: int
    """Total loop delay d [frames]."""
    config_toml: str
    """The plant's effective config as TOML."""


@dataclass(kw_only=True, eq=False)
class Science(Message):
    """Plant -> viewers, every science.decimation frames: the science camera."""

    frame: int
    """Plant frame number [frames]."""
    strehl: float
    """Instantaneous Strehl ratio at the science wavelength (peak over diffraction-limited peak) [-]."""
    strehl_long: float
    """Long-exposure Strehl ratio since the plant's last reset [-]."""
    psf: np.ndarray
    """Instantaneous PSF, float32 (n_px, n_px), normalised to the diffraction-limited peak [-]."""


# ---------------------------------------------------------------------------------------------
# Field rules: `enc` turns a Python value into its wire value, `dec` checks a wire value.


def _tname(v: Any) -> str:
    return type(v).__name__


class _Int:
    def __init__(self, lo: int = 0) -> None:
        self.lo = lo

    def enc(self, v: Any, where: str) -> int:
        if type(v) is int and self.lo <= v <= _MAX_INT:
            return v
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise MessageError(f"{where}: expected int, got {_tname(v)}", reason="type")
        return self._range(int(v), where)

    def dec(self, v: Any, where: str) -> int:
        if type(v) is int and self.lo <= v <= _MAX_INT:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageError(f"{where}: expected int, got {_tname(v)}", reason="type")
        return self._range(v, where)

    def _range(self, v: int, where: str) -> int:
        if not self.lo <= v <= _MAX_INT:
            raise MessageError(f"{where}: must be in {self.lo} .. 2**63-1, got {v}", reason="field")
        return v


class _Float:
    def __init__(self, positive: bool = False) -> None:
        self.positive = positive

    def enc(self, v: Any, where: str) -> float:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise MessageError(f"{where}: expected float, got {_tname(v)}", reason="type")
        return self._range(float(v), where)

    def dec(self, v: Any, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MessageError(f"{where}: expected float, got {_tname(v)}", reason="type")
        return self._range(float(v), where)

    def _range(self, v: float, where: str) -> float:
        if not math.isfinite(v):
            raise MessageError(f"{where}: non-finite value {v}", reason="nonfinite")
        if self.positive and v <= 0:
            raise MessageError(f"{where}: must be > 0, got {v}", reason="field")
        return v


class _Bool:
    def enc(self, v: Any, where: str) -> bool:
        if not isinstance(v, (bool, np.bool_)):
            raise MessageError(f"{where}: expected bool, got {_tname(v)}", reason="type")
        return bool(v)

    def dec(self, v: Any, where: str) -> bool:
        if not isinstance(v, bool):
            raise MessageError(f"{where}: expected bool, got {_tname(v)}", reason="type")
        return v


class _Str:
    def enc(self, v: Any, where: str) -> str:
        if not isinstance(v, str):
            raise MessageError(f"{where}: expected str, got {_tname(v)}", reason="type")
        return v

    dec = enc


def _enc_array(v: Any, where: str, dtype: np.dtype, ndim: int | None) -> dict:
    if not isinstance(v, np.ndarray):
        raise MessageError(f"{where}: expected a numpy array, got {_tname(v)}", reason="type")
    vd = v.dtype
    if vd is not dtype and (vd.kind != dtype.kind or vd.itemsize != dtype.itemsize):
        raise MessageError(f"{where}: dtype {vd} where {dtype.name} was expected", reason="dtype")
    if v.ndim != ndim and (ndim is not None or v.ndim > MAX_NDIM):
        want = ndim if ndim is not None else f"at most {MAX_NDIM}"
        raise MessageError(f"{where}: expected {want} dimension(s), got shape {v.shape}", reason="shape")
    if dtype.kind == "f":
        _check_finite(v, where)
    if vd is not dtype or not v.flags.c_contiguous:
        v = np.ascontiguousarray(v, dtype=dtype)
    return {"dtype": dtype.str, "shape": list(v.shape), "data": v.tobytes()}


def _dec_array(v: Any, where: str, dtype: np.dtype, ndim: int | None, max_elements: int | None = None) -> np.ndarray:
    try:
        dt, shape, data = v["dtype"], v["shape"], v["data"]
        ok = type(v) is dict and len(v) == 3
    except (KeyError, TypeError, IndexError):
        ok = False
    if not ok:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected an array map {{dtype, shape, data}}, got {_tname(v)}", reason="type")
        missing = sorted({"dtype", "shape", "data"} - v.keys())
        extra = sorted(repr(k) for k in v.keys() - {"dtype", "shape", "data"})
        what = f"missing {', '.join(missing)}" if missing else f"unknown key(s) {', '.join(extra)}"
        raise MessageError(f"{where}: array map {what}", reason="field")
    if dt != dtype.str:
        raise MessageError(f"{where}: dtype {dt!r} where {dtype.str!r} was expected", reason="dtype")
    if type(shape) is not list:
        raise MessageError(f"{where}: shape must be a list, got {_tname(shape)}", reason="type")
    if type(data) is not bytes:
        raise MessageError(f"{where}: data must be bytes, got {_tname(data)}", reason="type")
    count = 1
    for n in shape:
        if type(n) is not int or n < 0:
            raise MessageError(f"{where}: shape {shape} is not a list of non-negative ints", reason="shape")
        count *= n  # Python ints: no overflow, nothing allocated
    if len(shape) != ndim and (ndim is not None or len(shape) > MAX_NDIM):
        want = ndim if ndim is not None else f"at most {MAX_NDIM}"
        raise MessageError(f"{where}: expected {want} dimension(s), got shape {tuple(shape)}", reason="shape")
    if max_elements is not None and count > max_elements:
        raise MessageError(f"{where}: shape {tuple(shape)} has {count} elements (at most {max_elements})", reason="size")
    if count * dtype.itemsize != len(data):
        raise MessageError(f"{where}: shape {tuple(shape)} needs {count * dtype.itemsize} bytes, data has {len(data)}", reason="size")
    arr = np.frombuffer(data, dtype=dtype)  # read-only: a view on the immutable bytes
    if len(shape) != 1:
        arr = arr.reshape(shape)
    if dtype.kind == "f":
        _check_finite(arr, where)
    elif dtype.kind == "b" and count and np.frombuffer(data, dtype=np.uint8).max() > 1:
        raise MessageError(f"{where}: bool data holds bytes other than 0 and 1", reason="dtype")
    return arr


def _check_finite(a: np.ndarray, where: str) -> None:
    """Raise unless every value is finite (in blocks: no large temporary)."""
    flat = a if a.ndim == 1 else a.reshape(-1)
    n, block = flat.size, 1 << 16
    if n <= block:
        n_ok = np.count_nonzero(np.isfinite(flat))
    else:
        n_ok = sum(np.count_nonzero(np.isfinite(flat[i:i + block])) for i in range(0, n, block))
    if n_ok != n:
        raise MessageError(f"{where}: non-finite values ({n - n_ok} of {n})", reason="nonfinite")


class _Array:
    def __init__(self, dtype: np.dtype, ndim: int) -> None:
        self.dtype, self.ndim = dtype, ndim

    def enc(self, v: Any, where: str) -> dict:
        return _enc_array(v, where, self.dtype, self.ndim)

    def dec(self, v: Any, where: str) -> np.ndarray:
        return _dec_array(v, where, self.dtype, self.ndim)


class _Tensors:
    """str -> float32 array, MAX_POLICY_ELEMENTS in all."""

    def _names(self, v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map of named arrays, got {_tname(v)}", reason="type")
        for name in v:
            if not isinstance(name, str):
                raise MessageError(f"{where}: tensor name {name!r} is not a str", reason="type")
            if not name:
                raise MessageError(f"{where}: empty tensor name", reason="field")

    def enc(self, v: Any, where: str) -> dict:
        self._names(v, where)
        out, total = {}, 0
        for name, a in v.items():
            out[name] = _enc_array(a, f"{where}[{name!r}]", _F4, None)
            total += a.size
            if total > MAX_POLICY_ELEMENTS:
                raise MessageError(f"{where}: more than {MAX_POLICY_ELEMENTS} elements", reason="size")
        return out

    def dec(self, v: Any, where: str) -> dict:
        self._names(v, where)
        out, left = {}, MAX_POLICY_ELEMENTS
        for name, a in v.items():
            arr = _dec_array(a, f"{where}[{name!r}]", _F4, None, max_elements=left)
            left -= arr.size
            out[name] = arr
        return out


class _Arch:
    """Plain data only: str, int, float (finite), bool, None, lists and str-keyed maps of them."""

    def enc(self, v: Any, where: str) -> dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map, got {_tname(v)}", reason="type")
        return self._walk(v, where, 0, encoding=True)

    def dec(self, v: Any, where: str) -> dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map, got {_tname(v)}", reason="type")
        return self._walk(v, where, 0, encoding=False)

    def _walk(self, v: Any, where: str, depth: int, encoding: bool) -> Any:
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, int):
            if not -(2**63) <= v <= 2**64 - 1:
                raise MessageError(f"{where}: int {v} does not fit 64 bits", reason="field")
            return v
        if isinstance(v, float):
            if not math.isfinite(v):
                raise MessageError(f"{where}: non-finite value {v}", reason="nonfinite")
            return v
        if encoding and isinstance(v, np.generic) and v.dtype.kind in "biuf":
            return self._walk(v.item(), where, depth, encoding)
        if depth >= MAX_NESTING:
            raise MessageError(f"{where}: nested deeper than {MAX_NESTING}", reason="size")
        if isinstance(v, list) or (encoding and isinstance(v, tuple)):
            return [self._walk(x, f"{where}[{i}]", depth + 1, encoding) for i, x in enumerate(v)]
        if isinstance(v, dict):
            out = {}
            for k, x in v.items():
                if not isinstance(k, str):
                    raise MessageError(f"{where}: key {k!r} is not a str", reason="type")
                out[k] = self._walk(x, f"{where}[{k!r}]", depth + 1, encoding)
            return out
        raise MessageError(f"{where}: {_tname(v)} not allowed (only str, int, float, bool, None and lists/maps of them)", reason="type")


class _Counters:
    def enc(self, v: Any, where: str) -> dict:
        return self._check(v, where, encoding=True)

    def dec(self, v: Any, where: str) -> dict:
        return self._check(v, where, encoding=False)

    def _check(self, v: Any, where: str, encoding: bool) -> dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map, got {_tname(v)}", reason="type")
        out = {}
        num = (int, float, np.integer, np.floating) if encoding else (int, float)
        for k, x in v.items():
            if not isinstance(k, str):
                raise MessageError(f"{where}: key {k!r} is not a str", reason="type")
            if isinstance(x, (bool, np.bool_)) or not isinstance(x, num):
                raise MessageError(f"{where}[{k!r}]: expected int or float, got {_tname(x)}", reason="type")
            x = x.item() if isinstance(x, np.generic) else x
            if isinstance(x, float) and not math.isfinite(x):
                raise MessageError(f"{where}[{k!r}]: non-finite value {x}", reason="nonfinite")
            if isinstance(x, int) and not -(2**63) <= x <= _MAX_INT:
                raise MessageError(f"{where}[{k!r}]: int {x} does not fit 64 bits", reason="field")
            out[k] = x
        return out


_ENVELOPE = {"loop": _Str(), "session": _Str(), "seq": _Int(), "t_ns": _Int()}
_F32 = {1: _Array(_F4, 1), 2: _Array(_F4, 2)}
_SPECS: dict[type, dict[str, Any]] = {
    Obs: {"frame": _Int(), "obs": _F32[1], "residual_nm": _Float(), "safe_mode": _Bool()},
    Cmd: {"frame": _Int(), "command": _F32[1], "policy_version": _Int(), "controller": _Str()},
    ReplayChunk: {"episode": _Int(), "first_frame": _Int(), "obs": _F32[2], "actions": _F32[2],
                  "warmup": _Bool(), "policy_version": _Int()},
    PolicyWeights: {"policy_version": _Int(lo=1), "arch": _Arch(), "tensors": _Tensors()},
    Status: {"service": _Str(), "state": _Str(), "counters": _Counters(), "message": _Str()},
    Calibration: {"mask": _Array(_B1, 2), "modal_basis": _F32[2], "n_controlled": _Int(),
                  "command_matrix": _F32[2], "loop_hz": _Float(positive=True), "delay_frames": _Int(lo=1),
                  "config_toml": _Str()},
    Science: {"frame": _Int(), "strehl": _Float(), "strehl_long": _Float(), "psf": _F32[2]},
}
_SPECS = {cls: {**_ENVELOPE, **spec} for cls, spec in _SPECS.items()}
assert not any({"schema", "version"} & spec.keys() for spec in _SPECS.values()), "a field shadows the envelope"
_SUPPORTED = {cls: frozenset({VERSION}) for cls in _SPECS}
_KEYS = {cls: frozenset(spec) | {"schema", "version"} for cls, spec in _SPECS.items()}
_PLANS = {cls: tuple((key, rule.enc, rule.dec, f"{cls.__name__}.{key}") for key, rule in spec.items())
          for cls, spec in _SPECS.items()}


def _loop_error(loop: str) -> str | None:
    """Why `loop` is not a valid loop name, or None (cached: checked on every message)."""
    if len(loop) > MAX_LOOP_LEN:  # never cache a hostile megabyte string
        return f"loop name is {len(loop)} characters long (at most {MAX_LOOP_LEN})"
    return _short_loop_error(loop)


@functools.lru_cache(maxsize=64)
def _short_loop_error(loop: str) -> str | None:
    try:
        check_loop(loop)
    except ValueError as exc:
        return str(exc)
    return None


# ---------------------------------------------------------------------------------------------
# Cross-field checks (values already typed), the same on both sides; n_act only when decoding.


def _shape(where: str, arr: np.ndarray, want: tuple, label: str | None = None) -> None:
    if len(arr.shape) != len(want) or any(w is not None and w != n for w, n in zip(want, arr.shape)):
        shown = label or str(want)
        raise MessageError(f"{where}: expected shape {shown}, got {arr.shape}", reason="shape")


def _check(cls: type, v: dict, n_act: int | None) -> None:
    name = cls.__name__
    if cls is Obs or cls is Cmd:
        key = "obs" if cls is Obs else "command"
        if n_act is not None and v[key].shape != (n_act,):
            _shape(f"{name}.{key}", v[key], (n_act,))
    elif cls is ReplayChunk:
        obs, act = v["obs"], v["actions"]
        if not 1 <= obs.shape[0] <= MAX_REPLAY_FRAMES:
            raise MessageError(f"{name}.obs: {obs.shape[0]} frames (1 .. {MAX_REPLAY_FRAMES})", reason="size")
        want = (obs.shape[0], n_act)
        _shape(f"{name}.obs", obs, want, f"(T, {n_act if n_act is not None else 'n_act'})")
        _shape(f"{name}.actions", act, obs.shape, f"{obs.shape} (as obs)")
    elif cls is Status:
        if v["service"] not in SERVICES:
            raise MessageError(f"{name}.service: {v['service']!r} is not one of {', '.join(SERVICES)}", reason="field")
    elif cls is Calibration:
        mask = v["mask"]
        _shape(f"{name}.mask", mask, (mask.shape[0], mask.shape[0]), "(n_across, n_across)")
        n_valid = int(np.count_nonzero(mask))
        if n_act is not None and n_valid != n_act:
            raise MessageError(f"{name}.mask: {n_valid} valid actuators where {n_act} were expected", reason="shape")
        _shape(f"{name}.modal_basis", v["modal_basis"], (n_valid, None), f"({n_valid}, n_modes) (mask.sum() rows)")
        _shape(f"{name}.command_matrix", v["command_matrix"], (n_valid, None), f"({n_valid}, n_slopes) (mask.sum() rows)")
        n_modes = v["modal_basis"].shape[1]
        if not 1 <= v["n_controlled"] <= n_modes:
            raise MessageError(f"{name}.n_controlled: {v['n_controlled']} not in 1 .. {n_modes} (modal_basis columns)", reason="field")
    elif cls is Science:
        psf = v["psf"]
        _shape(f"{name}.psf", psf, (psf.shape[0], psf.shape[0]), "(n_px, n_px)")


# ---------------------------------------------------------------------------------------------
# The codec.


def encode(msg: Message) -> bytes:
    """The msgpack payload of `msg`; raises MessageError if a field is of the wrong type, dtype or rank, or not finite."""
    cls = type(msg)
    plan = _PLANS.get(cls)
    if plan is None:
        raise TypeError(f"encode() takes a po4ao message, not {cls.__name__}")
    loop = msg.loop
    if not isinstance(loop, str):
        raise MessageError(f"{cls.__name__}.loop: expected str, got {_tname(loop)}", reason="type")
    if (err := _loop_error(loop)) is not None:
        raise MessageError(f"{cls.__name__}.loop: {err}", reason="loop")
    wire: dict[str, Any] = {"schema": cls.SCHEMA, "version": VERSION}
    values = msg.__dict__
    for key, enc, _, where in plan:
        wire[key] = enc(values[key], where)
    _check(cls, values, None)
    return msgpack.packb(wire, use_bin_type=True)


def decode(payload: bytes, expected: type, *, loop: str | None = None, n_act: int | None = None,
           max_bytes: int = MAX_BYTES) -> Any:
    """Check a payload and return it as an `expected` message, or raise MessageError.

    Checks: size <= max_bytes; a msgpack map; schema of `expected`; a supported version; the loop
    (equal to `loop` when given); exactly the class's fields with the right types (a bool is not
    an int); arrays of exactly the wire dtype, rank and data length, finite; counts >= 0; and,
    when `n_act` is given, the actuator dimension of Obs.obs, Cmd.command, ReplayChunk.obs/actions
    and Calibration (mask.sum(), modal_basis and command_matrix rows). Arrays come back read-only.
    """
    spec = _SPECS.get(expected)
    plan = _PLANS.get(expected)
    if spec is None or plan is None:
        raise TypeError(f"decode() expects a po4ao message class, not {expected!r}")
    name = expected.__name__
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"decode() takes bytes, not {type(payload).__name__}")
    size = len(payload) if not isinstance(payload, memoryview) else payload.nbytes
    if size > max_bytes:
        raise MessageError(f"{name}: payload of {size} bytes exceeds the limit of {max_bytes}", reason="size")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, use_list=True,
                            max_bin_len=size, max_str_len=min(size, 64 * 2**20),
                            max_array_len=min(size, 2**20), max_map_len=min(size, 2**16), max_ext_len=0)
    except Exception as exc:  # msgpack raises several types (ValueError, FormatError, StackError, ...)
        raise MessageError(f"not a msgpack map: {type(exc).__name__}: {exc}", reason="msgpack") from None
    if not isinstance(d, dict):
        raise MessageError(f"not a msgpack map: got {_tname(d)}", reason="msgpack")

    schema = d.get("schema")
    if schema != expected.SCHEMA:
        if schema is None:
            raise MessageError(f"{name}: no 'schema' field", reason="schema")
        raise MessageError(f"{name}: schema {schema!r} where {expected.SCHEMA!r} was expected", reason="schema")
    version = d.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise MessageError(f"{expected.SCHEMA}: version must be an int, got {_tname(version)}", reason="version")
    if version not in _SUPPORTED[expected]:
        reads = ", ".join(map(str, sorted(_SUPPORTED[expected])))
        raise MessageError(f"unsupported version {version} of {expected.SCHEMA} (this build reads {reads})", reason="version")

    if d.keys() != _KEYS[expected]:
        extra = [k for k in d if k not in spec and k not in ("schema", "version")]
        if extra:
            raise MessageError(f"{name}: unknown field {extra[0]!r}", reason="field")
        missing = [k for k in spec if k not in d]
        raise MessageError(f"{name}: missing field {missing[0]!r}", reason="field")

    msg_loop = d["loop"]
    if not isinstance(msg_loop, str):
        raise MessageError(f"{name}.loop: expected str, got {_tname(msg_loop)}", reason="type")
    if loop is not None:
        if msg_loop != loop:
            raise MessageError(f"{name}.loop: loop {msg_loop!r} where {loop!r} was expected", reason="loop")
    elif (err := _loop_error(msg_loop)) is not None:
        raise MessageError(f"{name}.loop: {err}", reason="loop")

    values = {key: dec(d[key], where) for key, _, dec, where in plan}
    _check(expected, values, n_act)
    return expected(**values)
