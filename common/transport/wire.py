"""Field rules of the bus messages: what each field's value must be on the wire, declared once, on the field.

A message class declares every field with `wire(rule)` (`po4ao.common.transport.messages`):

    frame: int = wire(Int())
    obs: np.ndarray = wire(Array("<f4", "n_act"))

Each rule turns a Python value into its wire (msgpack) value (`enc`, before sending) and checks a
received wire value (`dec`), raising `MessageError` with the field's name and a `reason`. `text`
is the field's type as docs/protocol.md writes it (tests/unit/test_protocol_doc.py compares them).
Checks that involve several fields are not rules: each message class's `check` does them.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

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
_DTYPE_NAMES = {"<f4": "float32", "|b1": "bool", "<i8": "int64", "|u1": "uint8"}
"""Wire dtypes (numpy's `dtype.str`) and their names in docs/protocol.md."""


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
# Rules: `enc` turns a Python value into its wire value, `dec` checks a wire value.


def type_name(v: Any) -> str:
    """The type's name, as error texts show it."""
    return type(v).__name__


class Int:
    """A 64-bit int in lo .. 2**63-1 (a bool is not an int)."""

    def __init__(self, lo: int = 0) -> None:
        self.lo = lo
        self.text = f"int >= {lo}"

    def enc(self, v: Any, where: str) -> int:
        if type(v) is int and self.lo <= v <= _MAX_INT:
            return v
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise MessageError(f"{where}: expected int, got {type_name(v)}", reason="type")
        return self._range(int(v), where)

    def dec(self, v: Any, where: str) -> int:
        if type(v) is int and self.lo <= v <= _MAX_INT:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageError(f"{where}: expected int, got {type_name(v)}", reason="type")
        return self._range(v, where)

    def _range(self, v: int, where: str) -> int:
        if not self.lo <= v <= _MAX_INT:
            raise MessageError(f"{where}: must be in {self.lo} .. 2**63-1, got {v}", reason="field")
        return v


class Float:
    """A finite float (sent as float64), > 0 when `positive`; an int is accepted and made a float."""

    def __init__(self, positive: bool = False) -> None:
        self.positive = positive
        self.text = "float > 0" if positive else "float"

    def enc(self, v: Any, where: str) -> float:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise MessageError(f"{where}: expected float, got {type_name(v)}", reason="type")
        return self._range(float(v), where)

    def dec(self, v: Any, where: str) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise MessageError(f"{where}: expected float, got {type_name(v)}", reason="type")
        return self._range(float(v), where)

    def _range(self, v: float, where: str) -> float:
        if not math.isfinite(v):
            raise MessageError(f"{where}: non-finite value {v}", reason="nonfinite")
        if self.positive and v <= 0:
            raise MessageError(f"{where}: must be > 0, got {v}", reason="field")
        return v


class Bool:
    """True or False (an int is not a bool)."""

    text = "bool"

    def enc(self, v: Any, where: str) -> bool:
        if not isinstance(v, (bool, np.bool_)):
            raise MessageError(f"{where}: expected bool, got {type_name(v)}", reason="type")
        return bool(v)

    def dec(self, v: Any, where: str) -> bool:
        if not isinstance(v, bool):
            raise MessageError(f"{where}: expected bool, got {type_name(v)}", reason="type")
        return v


class Str:
    """A str."""

    text = "str"

    def enc(self, v: Any, where: str) -> str:
        if not isinstance(v, str):
            raise MessageError(f"{where}: expected str, got {type_name(v)}", reason="type")
        return v

    dec = enc


def _enc_array(v: Any, where: str, dtype: np.dtype, ndim: int | None) -> dict:
    if not isinstance(v, np.ndarray):
        raise MessageError(f"{where}: expected a numpy array, got {type_name(v)}", reason="type")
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
            raise MessageError(f"{where}: expected an array map {{dtype, shape, data}}, got {type_name(v)}", reason="type")
        missing = sorted({"dtype", "shape", "data"} - v.keys())
        extra = sorted(repr(k) for k in v.keys() - {"dtype", "shape", "data"})
        what = f"missing {', '.join(missing)}" if missing else f"unknown key(s) {', '.join(extra)}"
        raise MessageError(f"{where}: array map {what}", reason="field")
    if dt != dtype.str:
        raise MessageError(f"{where}: dtype {dt!r} where {dtype.str!r} was expected", reason="dtype")
    if type(shape) is not list:
        raise MessageError(f"{where}: shape must be a list, got {type_name(shape)}", reason="type")
    if type(data) is not bytes:
        raise MessageError(f"{where}: data must be bytes, got {type_name(data)}", reason="type")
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
        n_ok = int(np.count_nonzero(np.isfinite(flat)))
    else:
        n_ok = sum(int(np.count_nonzero(np.isfinite(flat[i:i + block]))) for i in range(0, n, block))
    if n_ok != n:
        raise MessageError(f"{where}: non-finite values ({n - n_ok} of {n})", reason="nonfinite")


class Array:
    """An array of exactly `dtype` ('<f4' or '|b1', numpy's `dtype.str`) with one dimension per
    label in `dims` (the labels name the sizes for the docs, e.g. 'n_act'; a message's `check`
    relates them); float arrays must be finite."""

    def __init__(self, dtype: str, *dims: str) -> None:
        assert dtype in _DTYPE_NAMES and dims, (dtype, dims)
        self.dtype, self.dims, self.ndim = np.dtype(dtype), dims, len(dims)
        self.text = f"{_DTYPE_NAMES[dtype]} ({', '.join(dims)}{',' if len(dims) == 1 else ''})"

    def enc(self, v: Any, where: str) -> dict:
        return _enc_array(v, where, self.dtype, self.ndim)

    def dec(self, v: Any, where: str) -> np.ndarray:
        return _dec_array(v, where, self.dtype, self.ndim)


class Tensors:
    """str -> float32 array, MAX_POLICY_ELEMENTS in all."""

    text = "map str -> float32 array"

    def _names(self, v: Any, where: str) -> None:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map of named arrays, got {type_name(v)}", reason="type")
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


class Arch:
    """Plain data only: str, int, float (finite), bool, None, lists and str-keyed maps of them."""

    text = "map"

    def enc(self, v: Any, where: str) -> dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map, got {type_name(v)}", reason="type")
        return self._walk(v, where, 0, encoding=True)

    def dec(self, v: Any, where: str) -> dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map, got {type_name(v)}", reason="type")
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
        raise MessageError(f"{where}: {type_name(v)} not allowed (only str, int, float, bool, None and lists/maps of them)", reason="type")


class Counters:
    """str -> finite int or float (numpy scalars are made Python ones when encoding)."""

    text = "map str -> int or float"

    def enc(self, v: Any, where: str) -> dict:
        return self._check(v, where, encoding=True)

    def dec(self, v: Any, where: str) -> dict:
        return self._check(v, where, encoding=False)

    def _check(self, v: Any, where: str, encoding: bool) -> dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map, got {type_name(v)}", reason="type")
        out = {}
        num = (int, float, np.integer, np.floating) if encoding else (int, float)
        for k, x in v.items():
            if not isinstance(k, str):
                raise MessageError(f"{where}: key {k!r} is not a str", reason="type")
            if isinstance(x, (bool, np.bool_)) or not isinstance(x, num):
                raise MessageError(f"{where}[{k!r}]: expected int or float, got {type_name(x)}", reason="type")
            x = x.item() if isinstance(x, np.generic) else x
            if isinstance(x, float) and not math.isfinite(x):
                raise MessageError(f"{where}[{k!r}]: non-finite value {x}", reason="nonfinite")
            if isinstance(x, int) and not -(2**63) <= x <= _MAX_INT:
                raise MessageError(f"{where}[{k!r}]: int {x} does not fit 64 bits", reason="field")
            out[k] = x
        return out



# ---------------------------------------------------------------------------------------------
# Declaring a field.


def wire(rule: Any, **kwargs: Any) -> Any:
    """A dataclass field whose wire rule is `rule` (kwargs: `default`, `default_factory`, ... of `dataclasses.field`)."""
    return dataclasses.field(metadata={"wire": rule}, **kwargs)


def rule_of(f: dataclasses.Field) -> Any:
    """The wire rule of a dataclass field declared with `wire` (KeyError if it has none)."""
    return f.metadata["wire"]
