"""Messages: round trips, plain-msgpack readability, and every way a payload is rejected."""

from __future__ import annotations

import copy
import dataclasses
import tracemalloc

import msgpack
import numpy as np
import pytest

from po4ao.common.geometry import DMGeometry
from po4ao.common.transport import messages as M
from po4ao.common.transport.messages import (
    REASONS,
    Calibration,
    Cmd,
    ControlReply,
    ControlRequest,
    MessageError,
    Obs,
    PolicyWeights,
    ReplayChunk,
    Science,
    Status,
    decode,
    encode,
)

LOOP = "papyrus"
GEOM = DMGeometry(17, 241)
N_ACT = GEOM.n_valid
ENVELOPE = {"schema", "version", "loop", "seq", "t_ns"}


def f32(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return rng.standard_normal(shape).astype(np.float32)


def sample(cls: type, seed: int = 0) -> M.Message:
    """A valid message of each type, for N_ACT actuators."""
    rng = np.random.default_rng(seed)
    env = dict(loop=LOOP, seq=42, t_ns=1_700_000_000_123_456_789)
    if cls is Obs:
        return Obs(**env, frame=1234, obs=f32(rng, N_ACT), residual_nm=87.5, safe_mode=False,
                   applied_command=f32(rng, N_ACT) * 0.1, applied_source="held", applied_frame=1230)
    if cls is Cmd:
        return Cmd(**env, frame=1234, command=f32(rng, N_ACT) * 0.1, policy_version=3, controller="po4ao")
    if cls is ReplayChunk:
        return ReplayChunk(**env, episode=7, first_frame=7000, obs=f32(rng, 50, N_ACT), actions=f32(rng, 50, N_ACT),
                           frames=np.arange(7000, 7050, dtype=np.int64), flags=rng.integers(0, 5, 50).astype(np.uint8),
                           warmup=True, policy_version=0)
    if cls is PolicyWeights:
        arch = {"kind": "conv", "history": 8, "filters": [32, 32], "lr": 1e-3, "clip": 0.08, "bias": True,
                "extra": None, "sub": {"ensemble": 3, "names": ["a", "b"], "grid": [[1, 2], [3, 4]]}}
        tensors = {"net.0.weight": f32(rng, 32, 16, 3, 3), "net.0.bias": f32(rng, 32), "scale": np.array(rng.random(), dtype=np.float32)}
        return PolicyWeights(**env, policy_version=5, arch=arch, tensors=tensors)
    if cls is Status:
        return Status(**env, service="actor", state="running",
                      counters={"frames": 10_000, "rejected_shape": 0, "latency_us_p99": 412.5}, message="ok")
    if cls is Calibration:
        return Calibration(**env, mask=GEOM.mask.copy(), modal_basis=f32(rng, N_ACT, N_ACT - 1), n_controlled=209,
                           command_matrix=f32(rng, N_ACT, 1800), loop_hz=500.0, delay_frames=2,
                           config_toml='name = "nominal"\n[loop]\nloop_hz = 500.0\n')
    if cls is Science:
        return Science(**env, frame=1230, strehl=0.42, strehl_long=0.38, psf=np.abs(f32(rng, 64, 64)), residual_nm=61.5,
                       residual_map=f32(rng, 60, 60), command=f32(rng, N_ACT) * 0.1, psf_long=np.abs(f32(rng, 64, 64)))
    if cls is ControlRequest:
        return ControlRequest(**env, service="actor", action="gain", value=0.35)
    if cls is ControlReply:
        return ControlReply(**env, service="actor", action="gain", accepted=True, reason="", message="gain 0.35: accepted",
                            effective="episode boundary", state={"controller": "integrator", "gain": 0.35, "hold": False, "episode": 3})
    raise AssertionError(cls)


ALL = [Obs, Cmd, ReplayChunk, PolicyWeights, Status, Calibration, Science, ControlRequest, ControlReply]


def fields_of(msg: M.Message) -> dict:
    return dict(vars(msg))


def assert_same(a, b, path="msg"):
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), path
        assert a.dtype == b.dtype and a.shape == b.shape, path
        assert np.array_equal(a, b), path
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        for k in a:
            assert_same(a[k], b[k], f"{path}[{k!r}]")
    else:
        assert type(a) is type(b) and a == b, path


# ---------------------------------------------------------------------------------------------
# Round trips.


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_round_trip(cls):
    msg = sample(cls)
    out = decode(encode(msg), cls, loop=LOOP, n_act=N_ACT)
    assert type(out) is cls
    assert_same(fields_of(msg), fields_of(out))
    for value in fields_of(out).values():
        arrays = value.values() if isinstance(value, dict) else [value]
        for arr in arrays:
            if isinstance(arr, np.ndarray):
                assert not arr.flags.writeable  # read-only views, documented
                with pytest.raises(ValueError):
                    arr.reshape(-1)[:1] = 0


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_readable_by_plain_msgpack(cls):
    msg = sample(cls)
    d = msgpack.unpackb(encode(msg))
    assert isinstance(d, dict)
    assert d.keys() == ENVELOPE | set(fields_of(msg))
    assert d["schema"] == f"po4ao.{cls.__name__}" and d["version"] == 1
    assert d["loop"] == LOOP and d["seq"] == 42 and d["t_ns"] == 1_700_000_000_123_456_789
    for key, value in fields_of(msg).items():
        if isinstance(value, np.ndarray):
            arr = d[key]
            assert set(arr) == {"dtype", "shape", "data"}
            assert arr["dtype"] == value.dtype.str and arr["dtype"] in ("|b1", "<f4", "<i8", "|u1")
            assert arr["shape"] == list(value.shape)
            assert np.array_equal(np.frombuffer(arr["data"], dtype=arr["dtype"]).reshape(arr["shape"]), value)
    if cls is PolicyWeights:
        w = d["tensors"]["net.0.weight"]
        assert w["dtype"] == "<f4" and w["shape"] == [32, 16, 3, 3] and len(w["data"]) == 32 * 16 * 9 * 4
        assert d["arch"] == msg.arch


def test_defaults_and_schema_names():
    cmd = Cmd(loop=LOOP, frame=0, command=np.zeros(N_ACT, np.float32), policy_version=0, controller="integrator")
    assert cmd.seq == 0 and cmd.t_ns > 1_600_000_000 * 10**9
    assert [c.SCHEMA for c in ALL] == [f"po4ao.{c.__name__}" for c in ALL]
    assert issubclass(MessageError, ValueError)


def test_encode_normalises_layout():
    """Non-contiguous and big-endian float32 arrays go out as C-order little-endian '<f4'."""
    rng = np.random.default_rng(1)
    base = f32(rng, 2 * N_ACT)
    cmd = sample(Cmd)
    cmd.command = base[::2]
    out = decode(encode(cmd), Cmd, n_act=N_ACT)
    assert np.array_equal(out.command, base[::2])
    cmd.command = base[:N_ACT].astype(">f4")
    d = msgpack.unpackb(encode(cmd))
    assert d["command"]["dtype"] == "<f4"
    assert np.array_equal(decode(encode(cmd), Cmd).command, base[:N_ACT])
    chunk = sample(ReplayChunk)
    chunk.obs = np.asfortranarray(chunk.obs)
    assert np.array_equal(decode(encode(chunk), ReplayChunk).obs, chunk.obs)


def test_numpy_scalars_accepted_on_encode():
    cmd = sample(Cmd)
    cmd.frame, cmd.policy_version = np.int64(5), np.uint32(2)
    out = decode(encode(cmd), Cmd)
    assert type(out.frame) is int and out.frame == 5 and out.policy_version == 2
    st = sample(Status)
    st.counters = {"n": np.int64(3), "x": np.float32(0.5)}
    assert decode(encode(st), Status).counters == {"n": 3, "x": 0.5}
    pw = sample(PolicyWeights)
    pw.arch = {"filters": (32, np.int64(64)), "lr": np.float64(1e-3)}
    assert decode(encode(pw), PolicyWeights).arch == {"filters": [32, 64], "lr": 1e-3}


# ---------------------------------------------------------------------------------------------
# Rejections. Each case edits the plain-msgpack map of a valid message, then decodes it.


def wire(cls: type) -> dict:
    return msgpack.unpackb(encode(sample(cls)))


def pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def arr_map(a: np.ndarray, dtype: str | None = None) -> dict:
    dtype = dtype or a.dtype.str
    return {"dtype": dtype, "shape": list(a.shape), "data": a.astype(dtype).tobytes()}


def edit(cls: type, fn) -> bytes:
    d = wire(cls)
    fn(d)
    return pack(d)


def _set(path, value):
    def fn(d):
        target = d
        for p in path[:-1]:
            target = target[p]
        target[path[-1]] = copy.deepcopy(value)
    return fn


def _del(key):
    return lambda d: d.pop(key)


def _cmd_with(a: np.ndarray, dtype: str | None = None):
    return _set(["command"], arr_map(a, dtype))


def _nan(d, value=np.nan, count=1):
    a = np.frombuffer(d["command"]["data"], np.float32).copy()
    a[:count] = value
    d["command"]["data"] = a.tobytes()


_z = np.zeros(N_ACT, np.float32)

# (id, class, payload builder, decode kwargs, reason, words the message must contain)
CASES = [
    ("schema", Cmd, lambda: edit(Cmd, _set(["schema"], "po4ao.Obs")), {}, "schema",
     "Cmd: schema 'po4ao.Obs' where 'po4ao.Cmd' was expected"),
    ("schema-missing", Cmd, lambda: edit(Cmd, _del("schema")), {}, "schema", "schema"),
    ("schema-obs-as-cmd", Obs, lambda: encode(sample(Cmd)), {}, "schema",
     "Obs: schema 'po4ao.Cmd' where 'po4ao.Obs' was expected"),
    ("version", Cmd, lambda: edit(Cmd, _set(["version"], 7)), {}, "version",
     "unsupported version 7 of po4ao.Cmd (this build reads 1)"),
    ("version-str", Cmd, lambda: edit(Cmd, _set(["version"], "1")), {}, "version", "version"),
    ("version-bool", Cmd, lambda: edit(Cmd, _set(["version"], True)), {}, "version", "version"),
    ("version-missing", Cmd, lambda: edit(Cmd, _del("version")), {}, "version", "version"),
    ("loop", Cmd, lambda: edit(Cmd, _set(["loop"], "other")), {"loop": LOOP}, "loop",
     "Cmd.loop: loop 'other' where 'papyrus' was expected"),
    ("loop-invalid", Cmd, lambda: edit(Cmd, _set(["loop"], "a/b")), {}, "loop", "Cmd.loop"),
    ("loop-type", Cmd, lambda: edit(Cmd, _set(["loop"], 3)), {}, "type", "Cmd.loop"),
    ("missing", Cmd, lambda: edit(Cmd, _del("frame")), {}, "field", "Cmd: missing field 'frame'"),
    ("missing-seq", Obs, lambda: edit(Obs, _del("seq")), {}, "field", "Obs: missing field 'seq'"),
    ("extra", Cmd, lambda: edit(Cmd, _set(["gain"], 0.4)), {}, "field", "Cmd: unknown field 'gain'"),
    ("extra-bytes-key", Cmd, lambda: edit(Cmd, _set([b"frame"], 1)), {}, "field", "unknown field b'frame'"),
    ("bool-as-int", Cmd, lambda: edit(Cmd, _set(["frame"], True)), {}, "type", "Cmd.frame: expected int, got bool"),
    ("str-as-int", Cmd, lambda: edit(Cmd, _set(["frame"], "12")), {}, "type", "Cmd.frame: expected int, got str"),
    ("float-as-int", Cmd, lambda: edit(Cmd, _set(["policy_version"], 1.0)), {}, "type", "Cmd.policy_version"),
    ("int-as-bool", Obs, lambda: edit(Obs, _set(["safe_mode"], 1)), {}, "type", "Obs.safe_mode: expected bool, got int"),
    ("bool-as-float", Obs, lambda: edit(Obs, _set(["residual_nm"], False)), {}, "type", "Obs.residual_nm"),
    ("int-as-str", Cmd, lambda: edit(Cmd, _set(["controller"], 1)), {}, "type", "Cmd.controller: expected str"),
    ("negative-frame", Cmd, lambda: edit(Cmd, _set(["frame"], -1)), {}, "field", "Cmd.frame"),
    ("negative-seq", Cmd, lambda: edit(Cmd, _set(["seq"], -5)), {}, "field", "Cmd.seq"),
    ("negative-episode", ReplayChunk, lambda: edit(ReplayChunk, _set(["episode"], -1)), {}, "field", "ReplayChunk.episode"),
    ("nan-float-field", Obs, lambda: edit(Obs, _set(["residual_nm"], float("nan"))), {}, "nonfinite", "Obs.residual_nm"),
    ("dtype-f8", Cmd, lambda: edit(Cmd, _cmd_with(_z, "<f8")), {}, "dtype",
     "Cmd.command: dtype '<f8' where '<f4' was expected"),
    ("dtype-big-endian", Cmd, lambda: edit(Cmd, _cmd_with(_z, ">f4")), {}, "dtype", "Cmd.command"),
    ("dtype-int", Cmd, lambda: edit(Cmd, _cmd_with(_z, "<i4")), {}, "dtype", "Cmd.command"),
    ("shape-240", Cmd, lambda: edit(Cmd, _cmd_with(_z[:240])), {"n_act": N_ACT}, "shape",
     "Cmd.command: expected shape (241,), got (240,)"),
    ("shape-obs-240", Obs, lambda: edit(Obs, _set(["obs"], arr_map(_z[:240]))), {"n_act": N_ACT}, "shape", "Obs.obs"),
    ("shape-rank", Cmd, lambda: edit(Cmd, _cmd_with(_z.reshape(1, -1))), {}, "shape", "Cmd.command: expected 1 dimension"),
    ("shape-negative", Cmd, lambda: edit(Cmd, _set(["command", "shape"], [-241])), {}, "shape", "Cmd.command"),
    ("shape-bool", Cmd, lambda: edit(Cmd, _set(["command", "shape"], [True])), {}, "shape", "Cmd.command"),
    ("shape-float", Cmd, lambda: edit(Cmd, _set(["command", "shape"], [241.0])), {}, "shape", "Cmd.command"),
    ("shape-not-list", Cmd, lambda: edit(Cmd, _set(["command", "shape"], 241)), {}, "type", "Cmd.command: shape"),
    ("nan", Cmd, lambda: edit(Cmd, _nan), {}, "nonfinite", "Cmd.command: non-finite values (1 of 241)"),
    ("inf", Cmd, lambda: edit(Cmd, lambda d: _nan(d, np.inf, 3)), {}, "nonfinite", "Cmd.command: non-finite values (3 of 241)"),
    ("-inf", Cmd, lambda: edit(Cmd, lambda d: _nan(d, -np.inf, 241)), {}, "nonfinite", "(241 of 241)"),
    ("nan-replay", ReplayChunk, lambda: edit(ReplayChunk, _set(["actions"], arr_map(np.full((3, N_ACT), np.nan, np.float32)))),
     {}, "nonfinite", "ReplayChunk.actions"),
    ("data-short", Cmd, lambda: edit(Cmd, _set(["command", "data"], bytes(4 * 240))), {}, "size",
     "Cmd.command: shape (241,) needs 964 bytes, data has 960"),
    ("data-odd", Cmd, lambda: edit(Cmd, _set(["command", "data"], bytes(4 * 241 + 1))), {}, "size", "Cmd.command"),
    ("data-str", Cmd, lambda: edit(Cmd, _set(["command", "data"], "x" * 964)), {}, "type", "Cmd.command: data"),
    ("array-as-list", Cmd, lambda: edit(Cmd, _set(["command"], [0.0] * N_ACT)), {}, "type", "Cmd.command"),
    ("array-missing-key", Cmd, lambda: edit(Cmd, _del_in("command", "data")), {}, "field", "Cmd.command: array map missing data"),
    ("array-extra-key", Cmd, lambda: edit(Cmd, _set(["command", "order"], "F")), {}, "field", "Cmd.command"),
    ("huge-shape", Cmd, lambda: edit(Cmd, _set(["command", "shape"], [10**12])), {}, "size", "Cmd.command"),
    ("huge-shape-2d", ReplayChunk, lambda: edit(ReplayChunk, _set(["obs", "shape"], [2**62, 2**62])), {}, "size",
     "ReplayChunk.obs"),
    ("huge-shape-u64", Cmd, lambda: edit(Cmd, _set(["command", "shape"], [2**64 - 1])), {}, "size", "Cmd.command"),
    ("truncated", Cmd, lambda: encode(sample(Cmd))[:-10], {}, "msgpack", "not a msgpack map"),
    ("trailing-bytes", Cmd, lambda: encode(sample(Cmd)) + b"\x00", {}, "msgpack", "not a msgpack map"),
    ("empty", Cmd, lambda: b"", {}, "msgpack", "not a msgpack map"),
    ("not-a-map", Cmd, lambda: pack([1, 2, 3]), {}, "msgpack", "not a msgpack map: got list"),
    ("ext-type", Cmd, lambda: pack({"schema": msgpack.ExtType(5, b"xx")}), {}, "msgpack", "not a msgpack map"),
    ("bad-utf8", Cmd, lambda: b"\x81\xa2\xff\xfe\x01", {}, "msgpack", "not a msgpack map"),
    ("oversize", Cmd, lambda: encode(sample(Cmd)), {"max_bytes": 512}, "size", "exceeds the limit of 512"),
    # ReplayChunk
    ("replay-T-mismatch", ReplayChunk, lambda: edit(ReplayChunk, _set(["actions"], arr_map(np.zeros((49, N_ACT), np.float32)))),
     {}, "shape", "ReplayChunk.actions"),
    ("replay-n_act", ReplayChunk, lambda: edit(ReplayChunk, _both(np.zeros((5, 240), np.float32))), {"n_act": N_ACT}, "shape",
     "ReplayChunk.obs: expected shape (T, 241), got (5, 240)"),
    ("replay-empty", ReplayChunk, lambda: edit(ReplayChunk, _both(np.zeros((0, N_ACT), np.float32))), {}, "size",
     "ReplayChunk.obs: 0 frames"),
    ("replay-too-long", ReplayChunk, lambda: edit(ReplayChunk, _both(np.zeros((M.MAX_REPLAY_FRAMES + 1, 1), np.float32))), {},
     "size", "ReplayChunk.obs: 100001 frames"),
    # PolicyWeights
    ("tensor-f8", PolicyWeights, lambda: edit(PolicyWeights, _set(["tensors", "scale"], arr_map(np.ones(3), "<f8"))), {},
     "dtype", "PolicyWeights.tensors['scale']: dtype '<f8'"),
    ("tensor-nan", PolicyWeights, lambda: edit(PolicyWeights, _set(["tensors", "scale"], arr_map(np.array([np.nan], np.float32)))),
     {}, "nonfinite", "PolicyWeights.tensors['scale']"),
    ("tensor-empty-name", PolicyWeights, lambda: edit(PolicyWeights, _set(["tensors", ""], arr_map(np.ones(1, np.float32)))),
     {}, "field", "PolicyWeights.tensors: empty tensor name"),
    ("tensor-bytes-name", PolicyWeights, lambda: edit(PolicyWeights, _set(["tensors", b"w"], arr_map(np.ones(1, np.float32)))),
     {}, "type", "PolicyWeights.tensors"),
    ("tensor-too-many", PolicyWeights,
     lambda: edit(PolicyWeights, _set(["tensors", "big"], {"dtype": "<f4", "shape": [M.MAX_POLICY_ELEMENTS + 1], "data": b""})),
     {}, "size", "PolicyWeights.tensors['big']"),
    ("tensor-rank", PolicyWeights, lambda: edit(PolicyWeights, _set(["tensors", "w"], arr_map(np.ones([1] * 9, np.float32)))),
     {}, "shape", "PolicyWeights.tensors['w']"),
    ("tensors-not-map", PolicyWeights, lambda: edit(PolicyWeights, _set(["tensors"], [1, 2])), {}, "type", "PolicyWeights.tensors"),
    ("arch-binary", PolicyWeights, lambda: edit(PolicyWeights, _set(["arch", "filters"], [32, b"\x80\x04"])), {}, "type",
     "PolicyWeights.arch['filters'][1]: bytes not allowed"),
    ("arch-nested-binary", PolicyWeights, lambda: edit(PolicyWeights, _set(["arch", "sub", "blob"], b"\x80\x04cos\nsystem")), {},
     "type", "PolicyWeights.arch['sub']['blob']"),
    ("arch-array-map", PolicyWeights, lambda: edit(PolicyWeights, _set(["arch", "w"], arr_map(np.ones(2, np.float32)))), {},
     "type", "PolicyWeights.arch['w']['data']"),
    ("arch-nan", PolicyWeights, lambda: edit(PolicyWeights, _set(["arch", "lr"], float("inf"))), {}, "nonfinite",
     "PolicyWeights.arch['lr']"),
    ("arch-too-deep", PolicyWeights, lambda: edit(PolicyWeights, _set(["arch", "deep"], _nested(40))), {}, "size",
     "PolicyWeights.arch['deep']"),
    ("arch-not-map", PolicyWeights, lambda: edit(PolicyWeights, _set(["arch"], "conv")), {}, "type", "PolicyWeights.arch"),
    ("policy-version-0", PolicyWeights, lambda: edit(PolicyWeights, _set(["policy_version"], 0)), {}, "field", "PolicyWeights.policy_version"),
    # Status
    ("status-service", Status, lambda: edit(Status, _set(["service"], "viewer")), {}, "field", "Status.service"),
    ("status-counter-bool", Status, lambda: edit(Status, _set(["counters", "ok"], True)), {}, "type", "Status.counters['ok']"),
    ("status-counter-str", Status, lambda: edit(Status, _set(["counters", "ok"], "yes")), {}, "type", "Status.counters['ok']"),
    ("status-counter-nan", Status, lambda: edit(Status, _set(["counters", "lat"], float("nan"))), {}, "nonfinite",
     "Status.counters['lat']"),
    # Calibration
    ("calib-mask-sum", Calibration, lambda: edit(Calibration, _set(["mask"], arr_map(np.ones((17, 17), bool)))), {"n_act": N_ACT},
     "shape", "Calibration.mask: 289 valid actuators where 241 were expected"),
    ("calib-mask-dtype", Calibration, lambda: edit(Calibration, _set(["mask"], arr_map(GEOM.mask.astype(np.uint8)))), {}, "dtype",
     "Calibration.mask: dtype '|u1' where '|b1' was expected"),
    ("calib-mask-bytes", Calibration, lambda: edit(Calibration, _set(["mask", "data"], GEOM.mask.astype(np.uint8).tobytes() * 2)),
     {}, "size", "Calibration.mask"),
    ("calib-mask-not-0-1", Calibration, lambda: edit(Calibration, _set(["mask", "data"], (GEOM.mask * 2).astype(np.uint8).tobytes())),
     {}, "dtype", "Calibration.mask: bool data"),
    ("calib-mask-square", Calibration, lambda: edit(Calibration, _set(["mask"], arr_map(GEOM.mask[:16]))), {}, "shape",
     "Calibration.mask"),
    ("calib-basis-rows", Calibration, lambda: edit(Calibration, _set(["modal_basis"], arr_map(np.zeros((240, 10), np.float32)))),
     {}, "shape", "Calibration.modal_basis"),
    ("calib-cm-rows", Calibration, lambda: edit(Calibration, _set(["command_matrix"], arr_map(np.zeros((242, 10), np.float32)))),
     {}, "shape", "Calibration.command_matrix"),
    ("calib-n-controlled", Calibration, lambda: edit(Calibration, _set(["n_controlled"], 241)), {}, "field",
     "Calibration.n_controlled"),
    ("calib-loop-hz", Calibration, lambda: edit(Calibration, _set(["loop_hz"], 0.0)), {}, "field", "Calibration.loop_hz"),
    ("calib-delay", Calibration, lambda: edit(Calibration, _set(["delay_frames"], 0)), {}, "field", "Calibration.delay_frames"),
    # Science
    ("science-psf-square", Science, lambda: edit(Science, _set(["psf"], arr_map(np.zeros((4, 5), np.float32)))), {}, "shape",
     "Science.psf"),
]


def _del_in(key, sub):
    return lambda d: d[key].pop(sub)


def _both(a):
    def fn(d):
        d["obs"] = arr_map(a)
        d["actions"] = arr_map(a)
    return fn


def _nested(depth):
    v = 1
    for _ in range(depth):
        v = [v]
    return v


@pytest.mark.parametrize("cls, build, kwargs, reason, words", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_rejected(cls, build, kwargs, reason, words):
    payload = build()
    with pytest.raises(MessageError) as info:
        decode(payload, cls, **kwargs)
    assert info.value.reason == reason, str(info.value)
    assert words in str(info.value)


def test_every_reason_is_tested():
    assert {c[4] for c in CASES} == set(REASONS)


def test_huge_declared_shape_allocates_nothing():
    payloads = [edit(Cmd, _set(["command", "shape"], [10**12])),
                edit(ReplayChunk, _set(["obs", "shape"], [10**9, 10**9])),
                edit(PolicyWeights, _set(["tensors", "w"], {"dtype": "<f4", "shape": [10**6, 10**6], "data": b"\0" * 16}))]
    tracemalloc.start()
    try:
        for payload, cls in zip(payloads, [Cmd, ReplayChunk, PolicyWeights]):
            with pytest.raises(MessageError) as info:
                decode(payload, cls)
            assert info.value.reason == "size"
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20


def test_random_bytes_always_message_error():
    rng = np.random.default_rng(20240611)
    for i in range(400):
        n = int(rng.integers(0, 3000))
        payload = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        if i % 4 == 0:
            payload = b"\x8f" + payload  # a map header, so the parser gets further
        for cls in (Cmd, PolicyWeights):
            with pytest.raises(MessageError) as info:
                decode(payload, cls, loop=LOOP, n_act=N_ACT)
            assert info.value.reason in REASONS


def test_every_truncation_is_message_error():
    payload = encode(sample(Obs))
    for cut in range(len(payload)):
        with pytest.raises(MessageError) as info:
            decode(payload[:cut], Obs)
        assert info.value.reason == "msgpack"


def test_corrupted_payloads_never_escape_message_error():
    """Random byte flips of valid payloads either decode to a valid message or raise MessageError."""
    rng = np.random.default_rng(7)
    originals = {cls: bytearray(encode(sample(cls))) for cls in (Obs, Cmd, Status, PolicyWeights)}
    for cls, original in originals.items():
        # flip bytes in the header part (the array data is mostly float bytes that stay valid)
        head = min(len(original), 400)
        for _ in range(150):
            payload = bytearray(original)
            for pos in rng.integers(0, head, int(rng.integers(1, 4))):
                payload[pos] = int(rng.integers(0, 256))
            try:
                msg = decode(bytes(payload), cls)
            except MessageError as exc:
                assert exc.reason in REASONS
            else:
                assert type(msg) is cls


# ---------------------------------------------------------------------------------------------
# The sender's side: encode refuses what decode would refuse.


@pytest.mark.parametrize("cls, change, reason, words", [
    (Cmd, {"command": np.zeros(N_ACT)}, "dtype", "Cmd.command: dtype float64 where float32 was expected"),
    (Cmd, {"command": np.full(N_ACT, np.nan, np.float32)}, "nonfinite", "Cmd.command: non-finite values (241 of 241)"),
    (Cmd, {"command": [0.0] * N_ACT}, "type", "Cmd.command"),
    (Cmd, {"command": np.zeros((1, N_ACT), np.float32)}, "shape", "Cmd.command"),
    (Cmd, {"frame": -1}, "field", "Cmd.frame"),
    (Cmd, {"frame": True}, "type", "Cmd.frame: expected int, got bool"),
    (Cmd, {"frame": 2**64}, "field", "Cmd.frame"),
    (Cmd, {"loop": "a/b"}, "loop", "Cmd.loop"),
    (Cmd, {"loop": ""}, "loop", "Cmd.loop"),
    (Obs, {"safe_mode": 0}, "type", "Obs.safe_mode"),
    (Obs, {"residual_nm": float("inf")}, "nonfinite", "Obs.residual_nm"),
    (Obs, {"applied_command": np.zeros(N_ACT - 1, np.float32)}, "shape", "Obs.applied_command"),
    (Obs, {"applied_source": "late"}, "field", "Obs.applied_source: 'late' is not one of actor, held, safe, none"),
    (Obs, {"applied_frame": 1234}, "field", "Obs.applied_frame: 1234 is not before frame 1234"),
    (Obs, {"applied_frame": -2}, "field", "Obs.applied_frame"),
    (PolicyWeights, {"tensors": {"w": np.ones(3)}}, "dtype", "PolicyWeights.tensors['w']"),
    (PolicyWeights, {"tensors": {"w": np.ones(3, np.float16)}}, "dtype", "PolicyWeights.tensors['w']"),
    (PolicyWeights, {"arch": {"blob": b"\x80"}}, "type", "PolicyWeights.arch['blob']"),
    (PolicyWeights, {"arch": {"w": np.ones(3, np.float32)}}, "type", "PolicyWeights.arch['w']"),
    (PolicyWeights, {"arch": {"f": print}}, "type", "PolicyWeights.arch['f']"),
    (PolicyWeights, {"policy_version": 0}, "field", "PolicyWeights.policy_version"),
    (Status, {"service": "bogus"}, "field", "Status.service"),
    (ReplayChunk, {"actions": np.zeros((3, N_ACT), np.float32)}, "shape", "ReplayChunk.actions"),
    (ReplayChunk, {"frames": np.arange(49, dtype=np.int64)}, "shape", "ReplayChunk.frames"),
    (ReplayChunk, {"frames": np.arange(7000, 7050)[::-1].copy()}, "field", "ReplayChunk.frames: row 0 is frame 7049"),
    (ReplayChunk, {"frames": np.r_[7000, np.arange(7000, 7049)]}, "field", "ReplayChunk.frames: not increasing"),
    (ReplayChunk, {"frames": np.arange(7000, 7050, dtype=np.int32)}, "dtype", "ReplayChunk.frames"),
    (ReplayChunk, {"flags": np.full(50, 5, np.uint8)}, "field", "ReplayChunk.flags: 5 is not a flag"),
    (ReplayChunk, {"flags": np.zeros(49, np.uint8)}, "shape", "ReplayChunk.flags"),
    (Calibration, {"mask": GEOM.mask.astype(np.uint8)}, "dtype", "Calibration.mask"),
    (Science, {"psf_long": np.zeros((32, 32), np.float32)}, "shape", "Science.psf_long"),
    (Science, {"residual_map": np.zeros((60, 59), np.float32)}, "shape", "Science.residual_map"),
    (ControlRequest, {"service": "console"}, "field", "ControlRequest.service: 'console' is not one of plant, actor, learner"),
    (ControlRequest, {"value": float("nan")}, "nonfinite", "ControlRequest.value"),
    (ControlRequest, {"on": 1}, "type", "ControlRequest.on: expected bool, got int"),
    (ControlReply, {"state": {"gain": [0.1]}}, "type", "ControlReply.state['gain']: list is not"),
])
def test_encode_rejects(cls, change, reason, words):
    msg = sample(cls)
    for k, v in change.items():
        setattr(msg, k, v)
    with pytest.raises(MessageError) as info:
        encode(msg)
    assert info.value.reason == reason, str(info.value)
    assert words in str(info.value)


def test_wrong_classes_are_programming_errors():
    with pytest.raises(TypeError):
        encode({"schema": "po4ao.Cmd"})  # type: ignore[arg-type]
    with pytest.raises(TypeError):
        decode(encode(sample(Cmd)), dict)
    with pytest.raises(TypeError):
        decode("not bytes", Cmd)  # type: ignore[arg-type]


def test_bytes_like_payloads():
    payload = encode(sample(Cmd))
    for p in (bytearray(payload), memoryview(payload)):
        assert decode(p, Cmd, n_act=N_ACT).frame == 1234


# ---------------------------------------------------------------------------------------------
# The session envelope field and the wire rules declared on the fields.


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_session_travels_in_the_envelope_and_must_be_a_str(cls):
    msg = sample(cls)
    msg.session = "9b9511fc3ab496177142f09cdd9a1fd6"
    wire = msgpack.unpackb(encode(msg))
    assert wire["session"] == msg.session
    assert decode(encode(msg), cls, loop=LOOP, n_act=N_ACT).session == msg.session
    assert decode(encode(sample(cls)), cls, loop=LOOP).session == ""  # the default: a sender without a token
    with pytest.raises(MessageError, match=rf"^{cls.__name__}\.session: expected str, got int$") as info:
        decode(msgpack.packb({**wire, "session": 5}), cls, loop=LOOP)
    assert info.value.reason == "type"
    msg.session = b"bytes"
    with pytest.raises(MessageError, match=rf"^{cls.__name__}\.session: expected str") as info:
        encode(msg)
    assert info.value.reason == "type"


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_every_field_declares_its_wire_rule_and_the_wire_map_follows_the_fields(cls):
    fields = dataclasses.fields(cls)
    assert all("wire" in f.metadata for f in fields), [f.name for f in fields if "wire" not in f.metadata]
    assert list(M.wire_fields(cls)) == [f.name for f in fields]
    # on the wire: schema, version, then every field in declaration order, envelope first
    assert list(msgpack.unpackb(encode(sample(cls)))) == ["schema", "version", *(f.name for f in fields)]


def test_wire_rules_say_their_type_as_the_protocol_doc_writes_it():
    from po4ao.common.transport import wire as W

    assert [W.Int().text, W.Int(lo=1).text, W.Float().text, W.Float(positive=True).text] == [
        "int >= 0", "int >= 1", "float", "float > 0"]
    assert W.Array("<f4", "n_act").text == "float32 (n_act,)" and W.Array("<f4", "n_act").ndim == 1
    assert W.Array("|b1", "n_across", "n_across").text == "bool (n_across, n_across)"
    assert M.wire_fields(Obs)["obs"].text == "float32 (n_act,)"
    assert set(M.MESSAGES) >= set(ALL)
