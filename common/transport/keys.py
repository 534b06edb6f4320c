"""Every Zenoh key expression of a loop, built here and nowhere else (docs/protocol.md lists them).

All keys live under ``po4ao/<loop>/``: the loop name isolates experiments sharing one network.
"""

from __future__ import annotations

import re

PREFIX = "po4ao"
"""First chunk of every key."""
SERVICES = ("plant", "actor", "learner")
"""The services that publish status and hold a liveliness token."""
MAX_LOOP_LEN = 64
"""Longest accepted loop name [characters]."""

_LOOP_RE = re.compile(r"[A-Za-z0-9_.\-]+")


def check_loop(loop: object) -> str:
    """Return `loop` if it is a valid loop name, else raise ValueError saying what is wrong.

    A loop name is one key chunk of 1..64 characters from ``[A-Za-z0-9_.-]``, not ``.`` or ``..``
    (loop names also name run folders on disk).
    """
    if not isinstance(loop, str):
        raise ValueError(f"loop name must be a str, got {type(loop).__name__}")
    if not loop:
        raise ValueError("loop name is empty")
    if len(loop) > MAX_LOOP_LEN:
        raise ValueError(f"loop name is {len(loop)} characters long (at most {MAX_LOOP_LEN})")
    if not _LOOP_RE.fullmatch(loop):
        bad = sorted({c for c in loop if not _LOOP_RE.fullmatch(c)})
        raise ValueError(f"loop name {loop!r} contains {''.join(bad)!r}; only letters, digits, '_', '.' and '-' are allowed")
    if loop in (".", ".."):
        raise ValueError(f"loop name {loop!r} is not allowed")
    return loop


def check_service(service: object) -> str:
    """Return `service` if it is one of SERVICES, else raise ValueError."""
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r}; expected one of {', '.join(SERVICES)}")
    return service  # type: ignore[return-value]


def check_zid(zid: object) -> str:
    """Return `zid` if it can be one key chunk naming a Zenoh session, else raise ValueError."""
    if not isinstance(zid, str) or not zid or "/" in zid or any(c in zid for c in "*$?#"):
        raise ValueError(f"not a Zenoh id: {zid!r}")
    return zid


class Keys:
    """The key expressions of one loop."""

    __slots__ = ("loop_name", "root", "obs", "cmd", "replay", "policy", "policy_latest", "calibration",
                 "science", "optical_gains", "alive_all", "console_any", "everything")

    def __init__(self, loop: str) -> None:
        self.loop_name = check_loop(loop)
        r = self.root = f"{PREFIX}/{loop}"
        self.obs = f"{r}/plant/obs"
        """Plant -> actor: one Obs per frame."""
        self.cmd = f"{r}/actor/cmd"
        """Actor -> plant: one Cmd per frame."""
        self.replay = f"{r}/actor/replay"
        """Actor -> learner: ReplayChunk, one per episode."""
        self.policy = f"{r}/learner/policy"
        """Learner -> actor: PolicyWeights, one per training cycle."""
        self.policy_latest = f"{r}/learner/policy/latest"
        """Learner's queryable: the latest PolicyWeights."""
        self.calibration = f"{r}/plant/calibration"
        """Plant's queryable: Calibration."""
        self.science = f"{r}/plant/science"
        """Plant -> anyone: decimated Science frames."""
        self.optical_gains = f"{r}/plant/optical_gains"
        """Plant -> the controllers: OpticalGains, one per probe of the sensor's optical gains."""
        self.alive_all = f"{r}/alive/*"
        """Every service's liveliness token."""
        self.console_any = f"{r}/alive/console/**"
        """Every operator console's liveliness token (`console_token`): the sessions a service takes
        control requests from."""
        self.everything = f"{r}/**"
        """Every key of this loop."""

    def status(self, service: str) -> str:
        """Key of a service's Status messages."""
        return f"{self.root}/{check_service(service)}/status"

    def alive(self, service: str) -> str:
        """Key of a service's liveliness token."""
        return f"{self.root}/alive/{check_service(service)}"

    def alive_token(self, service: str, zid: str) -> str:
        """Key of the liveliness token of one instance, naming its Zenoh session: the plant takes
        commands only from a session that holds an actor token (`alive_any`)."""
        return f"{self.alive(service)}/{check_zid(zid)}"

    def replay_resend(self, zid: str) -> str:
        """Queryable of one actor session: a replay chunk it shipped, by seq (the query's payload,
        ASCII digits), for a learner that missed it (a link that expired drops what was in flight)."""
        return f"{self.replay}/resend/{check_zid(zid)}"

    def replay_head(self, zid: str) -> str:
        """Queryable of one actor session: `ReplayHead`, how many replay chunks it has shipped (a
        learner finds a chunk lost after the newest it received from it)."""
        return f"{self.replay}/head/{check_zid(zid)}"

    def policy_held(self, zid: str) -> str:
        """Queryable of one actor session: `PolicyHeld`, the newest policy version it took (a
        learner numbers its versions after it)."""
        return f"{self.root}/actor/policy/held/{check_zid(zid)}"

    @property
    def policy_held_all(self) -> str:
        """Every actor session's `policy_held` queryable."""
        return f"{self.root}/actor/policy/held/*"

    def control(self, service: str) -> str:
        """A service's control queryable: a `ControlRequest` as the query's payload, a `ControlReply`
        back (po4ao.common.transport.control_link)."""
        return f"{self.root}/{check_service(service)}/control"

    def console_token(self, zid: str) -> str:
        """Key of the liveliness token of one operator console, naming its Zenoh session: a service
        obeys a `ControlRequest` only when its `session` holds one."""
        return f"{self.root}/alive/console/{check_zid(zid)}"

    def alive_any(self, service: str) -> str:
        """Key expression matching a service's token with or without an instance id."""
        return f"{self.alive(service)}/**"

    def token_zid(self, service: str, key: str) -> str | None:
        """The session id named by a token key of `service` (None for a token without one)."""
        base = self.alive(service)
        return key[len(base) + 1:] if key.startswith(base + "/") else None

    def console_zid(self, key: str) -> str | None:
        """The session id named by a console token key (None for any other key)."""
        base = f"{self.root}/alive/console/"
        zid = key[len(base):] if key.startswith(base) else ""
        return zid if zid and "/" not in zid else None

    def __repr__(self) -> str:
        return f"Keys({self.loop_name!r})"
