"""Bus messages and their msgpack codec (docs/protocol.md lists every key and message).

Every message is a msgpack map with the envelope ``schema`` ("po4ao.<Class>"), ``version`` (int),
``loop`` (str), ``session`` (str, the sender's Zenoh session id), ``seq`` (int >= 0, the sender's
sequence number) and ``t_ns`` (int, the sender's ``time.time_ns()``), plus the fields of its class. Arrays travel as self-describing maps
``{"dtype": "<f4", "shape": [...], "data": <raw little-endian bytes, C order>}`` so any msgpack
client can read them. Nothing is ever pickled or unpickled: a pickle from the network runs
arbitrary code.

Each field's wire rule is declared once, on the field (`wire(Int())`, rules in
`po4ao.common.transport.wire`); checks across fields are each class's `check`. The codec's tables
(`_SPECS`, `KEYS`, `_PLANS`) are derived from the dataclass fields.

`encode` checks a message before it leaves (types, dtypes, ranks, finite values) and `decode`
checks everything a hostile or out-of-date sender could get wrong, raising `MessageError` with a
`reason` the services count rejections by. Stateful checks (frame ordering, duplicate seq) are the
receiving service's job.

Decoded arrays are read-only views on the received bytes (``flags.writeable`` is False): copy one
(``arr.copy()``, ``torch.tensor(arr)``) before changing it in place.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import msgpack
import numpy as np

from po4ao.common.transport.keys import MAX_LOOP_LEN, SERVICES, check_loop
from po4ao.common.transport.wire import (  # noqa: F401 - re-exported: the messages' public names
    MAX_NDIM,
    MAX_NESTING,
    MAX_POLICY_ELEMENTS,
    REASONS,
    Arch,
    Array,
    Bool,
    Counters,
    Float,
    Int,
    MessageError,
    Str,
    Tensors,
    rule_of,
    type_name,
    wire,
)

VERSION = 1
"""The message version this build writes (and the only one it reads)."""
MAX_BYTES = 256 * 2**20
"""Default largest payload `decode` accepts [bytes]."""
MAX_REPLAY_FRAMES = 100_000
"""Most frames in one ReplayChunk [frames]."""
CONTROL_REASONS = ("untrusted", "action", "value", "service")
"""Reasons a service refuses a well-formed ControlRequest under (po4ao.common.transport.control_link):
'untrusted' (its `session` holds no console token of the loop), 'action' (unknown, or not available in
this service or mode), 'value' (out of range, or an unknown controller name), 'service' (addressed to
another service)."""
SERVICE_REASONS = ("publisher", "frame", "duplicate", "resend_seq", "query") + CONTROL_REASONS
"""Reasons a service counts a rejection under besides REASONS (which `decode` gives): 'publisher'
(a well-formed Cmd or Obs whose `session` holds no actor or plant token of the loop), 'frame' (a Cmd
for a frame later than the plant's current one), 'duplicate' (a ReplayChunk seq received twice),
'resend_seq' (a resent ReplayChunk of another seq than asked for), 'query' (a replay resend query
that is not a sequence number), and CONTROL_REASONS."""
ALL_REASONS = REASONS + SERVICE_REASONS
"""Every reason of a `rejected_<reason>` counter (docs/protocol.md, "Rejection reasons")."""


def _shape(where: str, arr: np.ndarray, want: tuple, label: str | None = None) -> None:
    if len(arr.shape) != len(want) or any(w is not None and w != n for w, n in zip(want, arr.shape)):
        shown = label or str(want)
        raise MessageError(f"{where}: expected shape {shown}, got {arr.shape}", reason="shape")


APPLIED_SOURCES = ("actor", "held", "safe", "none")
"""Values of Obs.applied_source."""
REPLAY_FLAGS = ("policy", "integrator", "held", "safe", "missing")
"""ReplayChunk.flags: the name of each code (the code is the index)."""
FLAG_POLICY, FLAG_INTEGRATOR, FLAG_HELD, FLAG_SAFE, FLAG_MISSING = range(len(REPLAY_FLAGS))


# ---------------------------------------------------------------------------------------------
# Messages: every field with its wire rule; `check` relates fields (values already typed, the
# same on both sides; `n_act` only when decoding).


@dataclass(kw_only=True, eq=False)
class Message:
    """Envelope fields shared by every message (construct messages with keyword arguments)."""

    SCHEMA: ClassVar[str] = ""

    loop: str = wire(Str())
    """Loop name (the <loop> of po4ao/<loop>/...)."""
    session: str = wire(Str(), default="")
    """Sender's Zenoh session id, as its liveliness token names it (lowercase hex; '' when it holds none).
    Receivers that act only on a token holder's messages (the plant on Cmd, the actor on Obs) check it."""
    seq: int = wire(Int(), default=0)
    """Sender's sequence number on this key, from 0 [-]."""
    t_ns: int = wire(Int(), default_factory=time.time_ns)
    """Sender's wall clock when the message was made (time.time_ns()) [ns]."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.SCHEMA = f"po4ao.{cls.__name__}"

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        """Raise MessageError unless the typed field values `v` agree with each other (and with
        `n_act`, the loop's actuator count, when given)."""


@dataclass(kw_only=True, eq=False)
class Obs(Message):
    """Plant -> actor, once per frame: the reconstructed residual."""

    frame: int = wire(Int())
    """Plant frame number t [frames]."""
    obs: np.ndarray = wire(Array("<f4", "n_act"))
    """o_t = C (s_t - s_ref), the residual in DM-command space, float32 (n_act,) [DM command units]."""
    residual_nm: float = wire(Float())
    """True residual wavefront rms over the pupil, for monitoring only (never for control) [nm]."""
    safe_mode: bool = wire(Bool())
    """True when the plant's internal integrator drives the DM (no actor command in time)."""
    applied_command: np.ndarray = wire(Array("<f4", "n_act"))
    """The command the DM took at the previous step, after the clamp: the v_(t-1) of v_t = leak v_(t-1) + a_t,
    the DM's and not the actor's intent (zeros at a plant session's first frame) [DM command units]."""
    applied_source: str = wire(Str())
    """What that command was (one of APPLIED_SOURCES): 'actor' (the Cmd answering frame t-1, as sent), 'held' (an
    earlier actor command held: a missed tick or a dropped command), 'safe' (the plant's internal integrator),
    'none' (a plant session's first frame: no previous step)."""
    applied_frame: int = wire(Int(lo=-1))
    """The Obs frame the applied command answered (t-1 for 'actor', earlier for 'held'; -1 for 'safe' and 'none') [frames]."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        if n_act is not None and v["obs"].shape != (n_act,):
            _shape("Obs.obs", v["obs"], (n_act,))
        _shape("Obs.applied_command", v["applied_command"], v["obs"].shape, f"{v['obs'].shape} (as obs)")
        if v["applied_source"] not in APPLIED_SOURCES:
            raise MessageError(f"Obs.applied_source: {v['applied_source']!r} is not one of {', '.join(APPLIED_SOURCES)}",
                               reason="field")
        if v["applied_frame"] >= v["frame"]:
            raise MessageError(f"Obs.applied_frame: {v['applied_frame']} is not before frame {v['frame']}", reason="field")


@dataclass(kw_only=True, eq=False)
class Cmd(Message):
    """Actor -> plant, once per frame: the full DM command answering one Obs."""

    frame: int = wire(Int())
    """The Obs frame this command answers [frames]."""
    command: np.ndarray = wire(Array("<f4", "n_act"))
    """Full DM command v_t, float32 (n_act,), finite; the plant clamps to |v| <= 1 [DM command units]."""
    policy_version: int = wire(Int())
    """Version of the policy that made it (0: no policy) [-]."""
    controller: str = wire(Str())
    """Control law that made it, e.g. 'integrator', 'po4ao'."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        if n_act is not None and v["command"].shape != (n_act,):
            _shape("Cmd.command", v["command"], (n_act,))


@dataclass(kw_only=True, eq=False)
class ReplayChunk(Message):
    """Actor -> learner, once per episode: the episode's observations and actions."""

    episode: int = wire(Int())
    """Episode number [-]."""
    first_frame: int = wire(Int())
    """Plant frame of row 0 [frames]."""
    obs: np.ndarray = wire(Array("<f4", "T", "n_act"))
    """Observations o_t, float32 (T, n_act), 1 <= T <= MAX_REPLAY_FRAMES; zeros in a 'missing' row [DM command units]."""
    actions: np.ndarray = wire(Array("<f4", "T", "n_act"))
    """The DM's actions a_t = v_t - leak v_(t-1), v the commands the DM took (Obs.applied_command of the next
    frame), float32 (T, n_act) [DM command units]."""
    frames: np.ndarray = wire(Array("<i8", "T"))
    """Plant frame of each row, increasing; row 0 is first_frame [frames]."""
    flags: np.ndarray = wire(Array("|u1", "T"))
    """How each row's action came to be (REPLAY_FLAGS): 0 policy (answered by the policy, applied as sent),
    1 integrator (answered by the actor's integrator: warm-up, guard, history refill; applied as sent),
    2 held (the DM held an earlier command: a missed tick, a skipped or dropped command), 3 safe (the plant's
    internal integrator), 4 missing (the frame's Obs never reached the actor: its obs row is zeros)."""
    warmup: bool = wire(Bool())
    """True for a warm-up episode (integrator plus exploration noise)."""
    policy_version: int = wire(Int())
    """Policy version that ran the episode (0: integrator only) [-]."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        obs, act = v["obs"], v["actions"]
        if not 1 <= obs.shape[0] <= MAX_REPLAY_FRAMES:
            raise MessageError(f"ReplayChunk.obs: {obs.shape[0]} frames (1 .. {MAX_REPLAY_FRAMES})", reason="size")
        want = (obs.shape[0], n_act)
        _shape("ReplayChunk.obs", obs, want, f"(T, {n_act if n_act is not None else 'n_act'})")
        _shape("ReplayChunk.actions", act, obs.shape, f"{obs.shape} (as obs)")
        frames, flags = v["frames"], v["flags"]
        _shape("ReplayChunk.frames", frames, obs.shape[:1], f"({obs.shape[0]},) (one per row)")
        _shape("ReplayChunk.flags", flags, obs.shape[:1], f"({obs.shape[0]},) (one per row)")
        if int(frames[0]) != v["first_frame"]:
            raise MessageError(f"ReplayChunk.frames: row 0 is frame {int(frames[0])}, first_frame {v['first_frame']}", reason="field")
        if frames.size > 1 and not np.all(np.diff(frames) > 0):
            raise MessageError("ReplayChunk.frames: not increasing", reason="field")
        if flags.size and int(flags.max()) >= len(REPLAY_FLAGS):
            raise MessageError(f"ReplayChunk.flags: {int(flags.max())} is not a flag (0 .. {len(REPLAY_FLAGS) - 1})", reason="field")


@dataclass(kw_only=True, eq=False)
class PolicyWeights(Message):
    """Learner -> actor, once per training cycle (and the reply of learner/policy/latest)."""

    policy_version: int = wire(Int(lo=1))
    """Policy version, from 1, increasing [-] (not `version`: that wire key is the message format's)."""
    arch: dict = wire(Arch())
    """Architecture config: str keys; values str, int, float, bool, None, or lists/maps of them."""
    tensors: dict = wire(Tensors())
    """Named parameters: non-empty str name -> finite float32 array (state_dict layout)."""
    trained_on_episode: int = wire(Int(lo=-1), default=-1)
    """The newest actor episode (ReplayChunk.episode) in the replay this policy was trained on (-1: none):
    a version the divergence guard took out is replaced only by one trained on the episode that tripped it [-]."""


@dataclass(kw_only=True, eq=False)
class ReplayHead(Message):
    """Reply of an actor's `actor/replay/head/<zid>`: how far its replay sequence has got."""

    shipped: int = wire(Int())
    """ReplayChunks this session has published: seqs 0 .. shipped-1 [chunks]."""


@dataclass(kw_only=True, eq=False)
class PolicyHeld(Message):
    """Reply of an actor's `actor/policy/held/<zid>`: the newest policy it took."""

    policy_version: int = wire(Int())
    """Newest policy version this session accepted (in the loop or waiting for the episode boundary;
    0: none); it refuses every version up to it [-]."""


@dataclass(kw_only=True, eq=False)
class Status(Message):
    """Any service -> monitors, about once a second."""

    service: str = wire(Str())
    """Sender: 'plant', 'actor' or 'learner'."""
    state: str = wire(Str())
    """Service state, e.g. 'starting', 'running', 'safe_mode', 'stopping'."""
    counters: dict = wire(Counters())
    """Named finite counters and gauges (str -> int or float), units in the name (e.g. 'latency_us_p99')."""
    message: str = wire(Str())
    """Human-readable note ('' when none)."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        if v["service"] not in SERVICES:
            raise MessageError(f"Status.service: {v['service']!r} is not one of {', '.join(SERVICES)}", reason="field")


@dataclass(kw_only=True, eq=False)
class Calibration(Message):
    """Reply of the plant's calibration queryable."""

    mask: np.ndarray = wire(Array("|b1", "n_across", "n_across"))
    """Valid actuators on the DM grid, bool (n_across, n_across); mask.sum() == n_act."""
    modal_basis: np.ndarray = wire(Array("<f4", "n_act", "n_modes"))
    """KL modes in DM command space, float32 (n_act, n_modes) [DM command units]."""
    n_controlled: int = wire(Int())
    """Controlled modes: the first n_controlled columns of modal_basis, 1 .. n_modes [-]."""
    command_matrix: np.ndarray = wire(Array("<f4", "n_act", "n_slopes"))
    """Reconstructor C: slopes -> DM command, float32 (n_act, n_slopes) [DM command units / slope unit]."""
    loop_hz: float = wire(Float(positive=True))
    """Loop (frame) rate [Hz]."""
    delay_frames: int = wire(Int(lo=1))
    """Total loop delay d [frames]."""
    config_toml: str = wire(Str())
    """The plant's effective config as TOML."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        mask = v["mask"]
        _shape("Calibration.mask", mask, (mask.shape[0], mask.shape[0]), "(n_across, n_across)")
        n_valid = int(np.count_nonzero(mask))
        if n_act is not None and n_valid != n_act:
            raise MessageError(f"Calibration.mask: {n_valid} valid actuators where {n_act} were expected", reason="shape")
        _shape("Calibration.modal_basis", v["modal_basis"], (n_valid, None), f"({n_valid}, n_modes) (mask.sum() rows)")
        _shape("Calibration.command_matrix", v["command_matrix"], (n_valid, None), f"({n_valid}, n_slopes) (mask.sum() rows)")
        n_modes = v["modal_basis"].shape[1]
        if not 1 <= v["n_controlled"] <= n_modes:
            raise MessageError(f"Calibration.n_controlled: {v['n_controlled']} not in 1 .. {n_modes} (modal_basis columns)",
                               reason="field")


@dataclass(kw_only=True, eq=False)
class Science(Message):
    """Plant -> viewers, every science.decimation frames: the science camera."""

    frame: int = wire(Int())
    """Plant frame number [frames]."""
    strehl: float = wire(Float())
    """Instantaneous Strehl ratio at the science wavelength (peak over diffraction-limited peak) [-]."""
    strehl_long: float = wire(Float())
    """Long-exposure Strehl ratio since the plant's last reset [-]."""
    psf: np.ndarray = wire(Array("<f4", "n_px", "n_px"))
    """Instantaneous PSF, float32 (n_px, n_px), normalised to the diffraction-limited peak [-]."""
    residual_nm: float = wire(Float())
    """True residual wavefront rms over the pupil at that frame, piston removed [nm]."""
    residual_map: np.ndarray = wire(Array("<f4", "n_pupil_px", "n_pupil_px"))
    """True residual optical path at that frame, float32 (n_pupil_px, n_pupil_px), 0 outside the pupil [nm]."""
    command: np.ndarray = wire(Array("<f4", "n_act"))
    """The command the DM took at the previous step, clamped (that frame's Obs.applied_command; the frame's optics show
    the one taken loop.delay_frames steps before), float32 (n_act,) [DM command units]."""
    psf_long: np.ndarray = wire(Array("<f4", "n_px", "n_px"))
    """Long exposure since the plant's last reset, float32 (n_px, n_px), normalised to the diffraction-limited peak [-]."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        psf = v["psf"]
        _shape("Science.psf", psf, (psf.shape[0], psf.shape[0]), "(n_px, n_px)")
        _shape("Science.psf_long", v["psf_long"], psf.shape, f"{psf.shape} (as psf)")
        rmap = v["residual_map"]
        _shape("Science.residual_map", rmap, (rmap.shape[0], rmap.shape[0]), "(n_pupil_px, n_pupil_px)")
        if n_act is not None and v["command"].shape != (n_act,):
            _shape("Science.command", v["command"], (n_act,))


OPTICAL_GAIN_RANGE = (0.05, 5.0)
"""Optical gains an OpticalGains message may carry (a sensor's response over its calibration) [-]:
the linear controllers divide their measurements by them, so a value near 0 must never arrive."""


@dataclass(kw_only=True, eq=False)
class OpticalGains(Message):
    """Plant -> controllers, every plant.optical_gain_every frames: the sensor's measured optical gains."""

    frame: int = wire(Int(lo=0))
    """Plant frame whose residual the gains were measured around [frames]."""
    gains: np.ndarray = wire(Array("<f4", "n_controlled"))
    """Optical gain of each controlled KL mode, in the calibration's order: its push-pull response around
    the loop's residual over its calibration's, float32 (n_controlled,), each in OPTICAL_GAIN_RANGE [-]."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        g = v["gains"]
        lo, hi = OPTICAL_GAIN_RANGE
        if g.size == 0 or g.min() < lo or g.max() > hi:
            raise MessageError(f"OpticalGains.gains: {g.size} values in [{g.min() if g.size else 0:.3g}, "
                               f"{g.max() if g.size else 0:.3g}], not 1 or more in [{lo}, {hi}]", reason="field")


@dataclass(kw_only=True, eq=False)
class ControlRequest(Message):
    """Console -> a service's `<service>/control` queryable (the query's payload)."""

    service: str = wire(Str())
    """The service addressed: 'plant', 'actor' or 'learner' (refused, reason 'service', by another one)."""
    action: str = wire(Str())
    """What to do (control_link.ACTIONS); 'state' changes nothing and answers the state."""
    controller: str = wire(Str(), default="")
    """Action 'controller': the controller to run (one of po4ao.actor.options.CONTROLLERS)."""
    value: float = wire(Float(), default=0.0)
    """Action 'gain' / 'leak': the new value [-]."""
    on: bool = wire(Bool(), default=False)
    """Action 'safe_mode' / 'hold': on or off."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        if v["service"] not in SERVICES:
            raise MessageError(f"ControlRequest.service: {v['service']!r} is not one of {', '.join(SERVICES)}", reason="field")


CONTROL_STATE_TYPES = (str, int, float, bool, np.bool_, np.integer, np.floating)
"""Types of the values of ControlReply.state (numpy scalars are sent as Python ones)."""


@dataclass(kw_only=True, eq=False)
class ControlReply(Message):
    """A service's answer to a ControlRequest (always sent, also on refusal)."""

    service: str = wire(Str())
    """The answering service: 'plant', 'actor' or 'learner'."""
    action: str = wire(Str())
    """The request's action ('' when the request could not be decoded)."""
    accepted: bool = wire(Bool())
    """True when the request was applied (or recorded for its effect point)."""
    reason: str = wire(Str())
    """'' when accepted; else the decoding's reason (REASONS) or one of CONTROL_REASONS."""
    message: str = wire(Str())
    """Human-readable: what was done, or why it was refused."""
    effective: str = wire(Str())
    """When it takes effect: 'now', 'next frame', 'episode boundary', 'after the current cycle'; '' when refused or for 'state'."""
    state: dict = wire(Arch())
    """The service's control state after the request: str keys, str / int / float / bool values."""

    @classmethod
    def check(cls, v: dict, n_act: int | None) -> None:
        if v["service"] not in SERVICES:
            raise MessageError(f"ControlReply.service: {v['service']!r} is not one of {', '.join(SERVICES)}", reason="field")
        for k, x in v["state"].items():
            if not isinstance(x, CONTROL_STATE_TYPES):
                raise MessageError(f"ControlReply.state[{k!r}]: {type_name(x)} is not a str, int, float or bool", reason="type")


MESSAGES: tuple[type[Message], ...] = (Obs, Cmd, ReplayChunk, PolicyWeights, ReplayHead, PolicyHeld, Status, Calibration, Science, OpticalGains,
            ControlRequest, ControlReply)
"""Every message class, in the order of docs/protocol.md."""


# ---------------------------------------------------------------------------------------------
# The codec's tables, derived from the fields: the wire rule of every field (envelope first), the
# exact set of wire keys, and each field's (key, enc, dec, name for errors).


def wire_fields(cls: type) -> dict[str, Any]:
    """Field name -> wire rule of a message class, envelope fields first (the wire order)."""
    return {f.name: rule_of(f) for f in dataclasses.fields(cls)}


_SPECS: dict[type[Message], dict[str, Any]] = {cls: wire_fields(cls) for cls in MESSAGES}
assert not any({"schema", "version"} & spec.keys() for spec in _SPECS.values()), "a field shadows the envelope"
_SUPPORTED = {cls: frozenset({VERSION}) for cls in _SPECS}
KEYS = {cls: frozenset(spec) | {"schema", "version"} for cls, spec in _SPECS.items()}
"""Every message's map keys on the wire: its fields and the envelope (the frames codec reads by them)."""
_PLANS = {cls: tuple((key, rule.enc, rule.dec, f"{cls.__name__}.{key}") for key, rule in spec.items())
          for cls, spec in _SPECS.items()}
CHECKS = {cls: cls.check for cls in _SPECS}
"""Every message's cross-field check (`Message.check`), the last step of a decode (the frames codec's too)."""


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
# The codec.


def encode(msg: Message) -> bytes:
    """The msgpack payload of `msg`; raises MessageError if a field is of the wrong type, dtype or rank, or not finite."""
    cls = type(msg)
    plan = _PLANS.get(cls)
    if plan is None:
        raise TypeError(f"encode() takes a po4ao message, not {cls.__name__}")
    loop = msg.loop
    if not isinstance(loop, str):
        raise MessageError(f"{cls.__name__}.loop: expected str, got {type_name(loop)}", reason="type")
    if (err := _loop_error(loop)) is not None:
        raise MessageError(f"{cls.__name__}.loop: {err}", reason="loop")
    wire: dict[str, Any] = {"schema": cls.SCHEMA, "version": VERSION}
    values = msg.__dict__
    for key, enc, _, where in plan:
        wire[key] = enc(values[key], where)
    CHECKS[cls](values, None)
    return msgpack.packb(wire, use_bin_type=True)


def decode(payload: bytes, expected: type[Message], *, loop: str | None = None, n_act: int | None = None,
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
        raise MessageError(f"not a msgpack map: got {type_name(d)}", reason="msgpack")

    schema = d.get("schema")
    if schema != expected.SCHEMA:
        if schema is None:
            raise MessageError(f"{name}: no 'schema' field", reason="schema")
        raise MessageError(f"{name}: schema {schema!r} where {expected.SCHEMA!r} was expected", reason="schema")
    version = d.get("version")
    if isinstance(version, bool) or not isinstance(version, int):
        raise MessageError(f"{expected.SCHEMA}: version must be an int, got {type_name(version)}", reason="version")
    if version not in _SUPPORTED[expected]:
        reads = ", ".join(map(str, sorted(_SUPPORTED[expected])))
        raise MessageError(f"unsupported version {version} of {expected.SCHEMA} (this build reads {reads})", reason="version")

    if d.keys() != KEYS[expected]:
        extra = [k for k in d if k not in spec and k not in ("schema", "version")]
        if extra:
            raise MessageError(f"{name}: unknown field {extra[0]!r}", reason="field")
        missing = [k for k in spec if k not in d]
        raise MessageError(f"{name}: missing field {missing[0]!r}", reason="field")

    msg_loop = d["loop"]
    if not isinstance(msg_loop, str):
        raise MessageError(f"{name}.loop: expected str, got {type_name(msg_loop)}", reason="type")
    if loop is not None:
        if msg_loop != loop:
            raise MessageError(f"{name}.loop: loop {msg_loop!r} where {loop!r} was expected", reason="loop")
    elif (err := _loop_error(msg_loop)) is not None:
        raise MessageError(f"{name}.loop: {err}", reason="loop")

    values = {key: dec(d[key], where) for key, _, dec, where in plan}
    CHECKS[expected](values, n_act)
    return expected(**values)
