"""What `po4ao run` and `po4ao up` share: the services' command lines, core placement, and a
bus session that watches the services' liveliness tokens and status messages."""

from __future__ import annotations

import dataclasses
import functools
import os
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from po4ao.actor.options import ActorOptions
from po4ao.common.config import BusConfig
from po4ao.common.service.options import to_argv
from po4ao.common.transport.bus import Bus, endpoint, free_port
from po4ao.common.transport.keys import Keys
from po4ao.common.transport.messages import MessageError, Status, decode
from po4ao.learner.options import LearnerOptions
from po4ao.plant.options import PlantOptions

from .children import ChildFailed, Children, console_script

SERVICES = ("plant", "actor", "learner")


def new_loop_name(prefix: str = "run") -> str:
    """A loop name no other run on the network uses."""
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


def core_plan() -> dict[str, Any]:
    """Cores for the services, from this process's affinity:
    - 3 or more: the actor, the plant and the learner each on a core of its own, the actor on
      SCHED_FIFO where permitted;
    - 2: the actor and the lockstep plant share the first (they alternate: one waits while the other
      computes) and the learner has the second to itself. The actor then runs at normal priority:
      beside the plant, SCHED_FIFO starved the plant's Zenoh threads until the link's lease expired,
      and an unpinned plant drifted onto the learner's core and slowed training ~1.5x (both measured
      on this 2-vCPU machine);
    - 1: nothing pinned."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) >= 3:
        return {"actor": cpus[0], "plant": cpus[1], "learner": cpus[2], "actor_realtime": True}
    if len(cpus) == 2:
        return {"actor": cpus[0], "plant": cpus[0], "learner": cpus[1], "actor_realtime": False}
    return {"actor": None, "plant": None, "learner": None, "actor_realtime": False}


def _no_rerun(service: str) -> list[str]:
    return []


def service_argv(service: str, config_path: Path, loop: str, listen: str | None, connect: list[str],
                 opts: Any = None, sets: Sequence[str] = ()) -> list[str]:
    """The command line of one service on the run's effective config file, with its options object."""
    argv = [console_script(f"po4ao-{service}"), "--scenario", str(config_path), "--loop", loop]
    for s in sets:
        argv += ["--set", s]
    if listen:
        argv += ["--listen", listen]
    for ep in connect:
        argv += ["--connect", ep]
    return argv + (to_argv(opts) if opts is not None else [])


def start_services(children: Children, *, config_path: Path, loop: str, endpoint: str, connect: list[str], logs: Path,
                   label: str, cores: Mapping[str, Any], plant: PlantOptions, actor: ActorOptions,
                   learner: LearnerOptions | None = None, sets: Sequence[str] = (),
                   rerun: Callable[[str], list[str]] | None = None) -> tuple[str, ...]:
    """Start the plant (listening on `endpoint`), the learner (when `learner` is given: PO4AO) and the
    actor (connecting to the plant and to `connect`), each with its options and `rerun(service)`'s
    flags; the cores come from `cores` (`core_plan`). Returns the services started.
    The actor waits for the plant's calibration and, with a learner, for the learner; the lockstep
    plant waits for the actor before frame 0."""
    everyone = [endpoint, *connect]
    plant = dataclasses.replace(plant, progress=False)
    rerun = rerun or _no_rerun
    children.start("plant", service_argv("plant", config_path, loop, endpoint, connect, plant, sets) + rerun("plant"),
                   logs / f"plant-{label}.log", cpu=cores["plant"])
    started: tuple[str, ...] = ("plant", "actor")
    if learner is not None:
        started += ("learner",)
        learner = dataclasses.replace(learner, cpu=cores["learner"])
        children.start("learner", service_argv("learner", config_path, loop, None, everyone, learner, sets) + rerun("learner"),
                       logs / f"learner-{label}.log")
    actor = dataclasses.replace(actor, cpu=cores["actor"], realtime=actor.realtime and cores.get("actor_realtime", True))
    children.start("actor", service_argv("actor", config_path, loop, None, everyone, actor, sets) + rerun("actor"),
                   logs / f"actor-{label}.log")
    return started


class Watch:
    """The supervisor's own bus session: liveliness of the services and their latest Status."""

    def __init__(self, loop: str, connect: list[str]):
        self.keys = Keys(loop)
        self.bus = Bus(BusConfig(loop=loop, connect=list(connect)), role="client")
        self.alive: dict[str, threading.Event] = {s: threading.Event() for s in SERVICES}
        self.status: dict[str, Status] = {}
        self._lock = threading.Lock()
        for s in SERVICES:
            self.bus.watch_liveliness(self.keys.alive_any(s), functools.partial(self._on_alive, s))
            self.bus.subscribe_callback(self.keys.status(s), self._on_status)

    def _on_alive(self, service: str, _key: str, up: bool) -> None:
        (self.alive[service].set if up else self.alive[service].clear)()

    def _on_status(self, sample: Any) -> None:
        try:
            st = decode(sample.payload, Status, loop=self.keys.loop_name)
        except MessageError:
            return  # not ours to count: the services count what they receive
        with self._lock:
            self.status[st.service] = st

    def latest(self, service: str) -> Status | None:
        with self._lock:
            return self.status.get(service)

    def counter(self, service: str, name: str, default: float = 0.0) -> float:
        st = self.latest(service)
        return float(st.counters.get(name, default)) if st is not None else default

    def wait_alive(self, services: tuple[str, ...], children: Children, stop: threading.Event, timeout_s: float) -> bool:
        """Wait for the liveliness token of each service (children checked meanwhile); False if stopped.
        Raises ChildFailed for a child that dies, TimeoutError after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while not all(self.alive[s].is_set() for s in services):
            if stop.wait(0.1):
                return False
            children.check("while starting")
            if time.monotonic() > deadline:
                missing = [s for s in services if not self.alive[s].is_set()]
                raise TimeoutError(f"no liveliness token from {', '.join(missing)} after {timeout_s:.0f} s")
        return True

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> Watch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def plant_endpoint() -> str:
    """A free loopback endpoint for a plant to listen on."""
    return endpoint(free_port())


__all__ = ["SERVICES", "ChildFailed", "Watch", "core_plan", "new_loop_name", "plant_endpoint", "service_argv", "start_services"]
