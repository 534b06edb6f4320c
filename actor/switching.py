"""The operator's hand on the actor: the controller switched, and the integrator law's settings
changed, while the loop runs, at the episode boundaries of the runner in the loop.

`SwitchingRunner` is the `po4ao.actor.runner.Runner` that the frame loop drives. It hands every Obs
to the runner in the loop. Requests (`handle`, on the control link's thread: checked, recorded under
a lock, nothing else) raise one flag; while it is up, each Obs is first asked whether it opens a new
episode of the runner in the loop (`Runner.at_boundary`). At that Obs, before it is answered:

- the settings go to every runner built (`Runner.configure`): gain and leak of the integrator law
  (the integrator controller's; PO4AO's warm-up / guard / refill integrator takes the gain and keeps
  control.leak, which its model learned the loop with), PO4AO's hold (newer policy versions wait,
  the newest kept); a requested warm-up restart goes to PO4AO's runner (its next episode start);
- a requested controller, once built, takes the loop: the outgoing runner parks (`Runner.park`:
  row t-1 final with Obs t, its episode closed and shipped, no row left open), the incoming one
  takes Obs t as a first Obs (a new episode; PO4AO's integrator answers until its history is
  refilled). Every row is counted by exactly one runner. Runners are built on first request, on a
  background thread (a modal filter's pseudo-inverse takes milliseconds), and kept: back in the
  loop, each finds its state (PO4AO's policy and guard reference, the tuned gains, a fit).

PO4AO's runner, when the actor has one (started with --controller po4ao: the replay and policy
links are on), takes every policy offered, in the loop or parked, and ships its episodes. An actor
started without learning refuses po4ao: its links are not running, and starting them mid-run would
be a second, untested way to join the learner. With nothing asked, the per-frame cost is one
attribute test and a delegated call.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
from collections.abc import Callable
from typing import Any

import numpy as np

from po4ao.common.config import Config
from po4ao.common.control.optical_gains import OpticalGainCompensation
from po4ao.common.service.affinity import background_thread
from po4ao.common.transport.control_link import ControlRefused
from po4ao.common.transport.messages import ControlRequest, Obs, ReplayChunk

from .options import CONTROLLERS
from .runner import Learning, Runner

log = logging.getLogger("po4ao.actor")

BOUNDARY = "episode boundary"
"""ControlReply.effective of every change the actor accepts."""


@dataclasses.dataclass
class Settings:
    """What the operator asked for (the actor's config until then)."""

    controller: str
    """The controller to run (one of CONTROLLERS)."""
    gain: float
    """The integrator law's gain [-]."""
    leak: float
    """The integrator controller's leak [-]."""
    hold: bool = False
    """PO4AO: keep newer policy versions waiting."""
    warmup: bool = False
    """PO4AO: a warm-up restart not yet passed to its runner."""


class SwitchingRunner:
    """The runner in the loop, switched and set at its episode boundaries (see the module).

    runner: the one the actor starts with, for `controller`; build(name): a new runner for a
    controller (called on a background thread, or in `handle` with background=False: tests);
    learning: the actor ships replay and takes weights (PO4AO may run)."""

    def __init__(self, runner: Runner, controller: str, build: Callable[[str], Runner], cfg: Config, *,
                 learning: bool, background: bool = True):
        self._runners: dict[str, Runner] = {controller: runner}
        self._optical_gains: tuple[int, np.ndarray] | None = None  # the newest OpticalGains (frame, gains)
        self._active = runner
        self.in_loop = controller
        """The controller in the loop (its runner answers the next frame)."""
        self._build = build
        self.learning = bool(learning)
        self._po4ao: Any = runner if isinstance(runner, Learning) else None  # PO4AO's EpisodeRunner (None: no learning)
        self.background = background
        self._lock = threading.Lock()
        self._asked = Settings(controller, float(cfg.control.gain), float(cfg.control.leak))
        self._building: set[str] = set()
        self._due = False  # something waits for the next boundary: the one per-frame test
        self.build_error = ""
        """Why the last runner build failed ('' before)."""
        self.switches = 0
        """Controller switches done [-] ..."""
        self.last_switch: tuple[int, int, str, str] | None = None
        """... and the last: (frame, loop episode, from, to)."""
        self._episodes_before = 0  # episodes the loop ran under earlier runners' stints
        self._stint_start = 0  # the active runner's episode count when it took the loop
        self.answered_by: str = runner.answered_by
        """The law that answered the last step (the Cmd's `controller`) ..."""
        self.answered_version: int = runner.answered_version
        """... and its policy version (0: none) [-]."""

    # -- the hot path --------------------------------------------------------------------------------
    def step(self, obs: Obs) -> np.ndarray:
        if self._due and self._active.at_boundary(obs):
            self._boundary(obs)
        r = self._active
        v = r.step(obs)
        # copied, not delegated properties: the frame loop reads both every frame (~50 ns less)
        self.answered_by, self.answered_version = r.answered_by, r.answered_version
        return v

    def observe(self, obs: Obs) -> None:
        if self._due and self._active.at_boundary(obs):
            self._boundary(obs)
        self._active.observe(obs)

    def prepare_next(self) -> bool:
        return self._active.prepare_next()

    @property
    def policy_version(self) -> int:
        return self._active.policy_version

    @property
    def guard_events(self) -> int:
        """Guard events of every runner built (PO4AO's and the predictor's guards; the others have none) [-]."""
        return sum(r.guard_events for r in tuple(self._runners.values()))

    # -- the Runner's other members ------------------------------------------------------------------
    @property
    def phase(self) -> str:
        return self._active.phase

    @property
    def controller(self) -> str:
        return self._active.controller

    @property
    def episode(self) -> int:
        """The loop's episode: those closed under every runner's stints in the loop [-] (PO4AO's own,
        with no switch)."""
        return self._episodes_before + self._active.episode - self._stint_start

    @property
    def guard_reason(self) -> str:
        """Why the guard of the runner in the loop last fired ('' if it has not)."""
        return self._active.guard_reason

    @property
    def suspended_version(self) -> int:
        return self._po4ao.suspended_version if self._po4ao is not None else 0

    @property
    def counters(self) -> dict[str, int]:
        """Every runner's counters, summed by name (rows by flag over all of them), and the switches."""
        out: dict[str, int] = {}
        for r in self.runners():
            for k, v in r.counters.items():
                out[k] = out.get(k, 0) + int(v)
        out["controller_switches"] = self.switches
        return out

    def take_finished(self) -> ReplayChunk | None:
        return self._po4ao.take_finished() if self._po4ao is not None else None

    def finish(self) -> None:
        self._active.finish()  # the parked ones hold no open row

    def build_policy(self, arch: dict[str, Any], tensors: dict[str, np.ndarray]) -> Any | None:
        return self._po4ao.build_policy(arch, tensors) if self._po4ao is not None else None

    def offer_policy(self, policy: Any, version: int, trained_on_episode: int = -1) -> bool:
        return self._po4ao.offer_policy(policy, version, trained_on_episode) if self._po4ao is not None else False

    def at_boundary(self, obs: Obs) -> bool:
        return self._active.at_boundary(obs)

    def awaited_training(self, obs: Obs) -> int:
        # a parked PO4AO waits for nothing: the loop is not its own
        learner: Any = self._po4ao
        in_loop = learner is not None and self._active is learner
        return learner.awaited_training(obs) if in_loop else -1

    def park(self, obs: Obs) -> None:
        self._active.park(obs)

    def offer_optical_gains(self, frame: int, gains: np.ndarray) -> None:
        """The plant's newest optical-gain measurement, for every runner that compensates for them (and
        for those built later)."""
        with self._lock:
            self._optical_gains = (frame, gains)
            runners = tuple(self._runners.values())
        for r in runners:
            _offer_optical_gains(r, frame, gains)

    def configure(self, gain: float, leak: float, hold: bool) -> None:
        for r in self.runners():
            r.configure(gain, leak, hold)

    def runners(self) -> tuple[Runner, ...]:
        """Every runner built, the one in the loop included."""
        with self._lock:
            return tuple(self._runners.values())

    def runner(self, controller: str) -> Runner | None:
        """The runner of `controller`, if built."""
        return self._runners.get(controller)

    # -- the boundary ----------------------------------------------------------------------------------
    def _boundary(self, obs: Obs) -> None:
        """Obs t opens an episode of the runner in the loop: settings in, then the switch (if built)."""
        with self._lock:
            asked = dataclasses.replace(self._asked)
            self._asked.warmup = False
            incoming = self._runners.get(asked.controller)
            self._due = incoming is None  # still being built: a later boundary
            runners = tuple(self._runners.values())
        for r in runners:
            r.configure(asked.gain, asked.leak, asked.hold)
        if asked.warmup and self._po4ao is not None:
            self._po4ao.restart_warmup()
        if incoming is not None and incoming is not self._active:
            outgoing = self._active
            outgoing.park(obs)
            self._episodes_before += outgoing.episode - self._stint_start
            self._stint_start = incoming.episode
            was, self._active, self.in_loop = self.in_loop, incoming, asked.controller
            self.last_switch = (int(obs.frame), self.episode, was, asked.controller)
            self.switches += 1

    # -- requests (the control link's thread) ----------------------------------------------------------
    def handle(self, req: ControlRequest) -> tuple[str, str]:
        """A trusted request for the actor: checked and recorded for the next boundary; (effective,
        message) for the reply. ControlRefused: 'value' (out of range, unknown controller), 'action'
        (unknown, or not available in this actor)."""
        action = req.action
        if action == "controller":
            return self._ask_controller(str(req.controller))
        if action == "gain":
            g = _number(req.value, "gain")
            if not 0.0 <= g <= 1.0:
                raise ControlRefused("value", f"gain {g:g} is outside [0, 1]")
            self._record(gain=g)
            return BOUNDARY, (f"gain {g:g} for the integrator law from the next episode boundary (the integrator "
                              f"controller, and PO4AO's warm-up / guard / history-refill integrator; modal-gains and "
                              f"predictive keep their tuned or fitted law)")
        if action == "leak":
            lk = _number(req.value, "leak")
            if not 0.0 < lk <= 1.0:
                raise ControlRefused("value", f"leak {lk:g} is outside (0, 1]")
            self._record(leak=lk)
            return BOUNDARY, (f"leak {lk:g} for the integrator controller from the next episode boundary (PO4AO "
                              f"keeps control.leak, its model learned the loop with it; modal-gains and predictive "
                              f"keep theirs)")
        if action in ("warmup", "hold"):
            if self._po4ao is None:
                raise ControlRefused("action", f"{action}: only with PO4AO, and this actor runs no PO4AO runner "
                                               f"(started as {self._runner_names()}, without learning)")
            where = "the next episode boundary" if self.in_loop == "po4ao" else "PO4AO's next episode (when back in the loop)"
            if action == "warmup":
                self._record(warmup=True)
                return BOUNDARY, (f"a new warm-up of {self._po4ao.hp.warmup_episodes} episodes from {where}: "
                                  f"integrator + exploration noise from sigma_max again; policy and learner keep their state")
            on = bool(req.on)
            self._record(hold=on)
            return BOUNDARY, (f"hold on: policy version {self._po4ao.policy_version} stays; newer versions wait "
                              f"(the newest kept) from {where}" if on else
                              f"hold off: the newest waiting version goes in at {where}")
        raise ControlRefused("action", f"the actor has no action {action!r}")

    def _ask_controller(self, name: str) -> tuple[str, str]:
        if name not in CONTROLLERS:
            raise ControlRefused("value", f"unknown controller {name!r}; expected one of {', '.join(CONTROLLERS)}")
        if name == "po4ao" and self._po4ao is None:
            raise ControlRefused("action", "this actor was started without learning: restart it with --controller po4ao")
        with self._lock:
            self._asked.controller = name
            self._due = True
            build = name not in self._runners and name not in self._building
            if build:
                self._building.add(name)
        if name == self.in_loop:
            return "now", f"{name} is in the loop already (a switch asked before is cancelled)"
        if build:
            if self.background:
                threading.Thread(target=self._build_runner, args=(name,), name=f"build-{name}", daemon=True).start()
            else:
                self._build_runner(name)
        return BOUNDARY, f"{self.in_loop} -> {name} at the next episode boundary of {self.in_loop}" + (
            " (its runner is being built: the first boundary after it is ready)" if build and self.background else "")

    def _build_runner(self, name: str) -> None:
        """A runner for `name`, kept for its first boundary; a failure puts the request back to the loop's."""
        if self.background:
            background_thread()
        try:
            runner = self._build(name)
        except Exception as exc:  # noqa: BLE001 - a failed build leaves the loop as it is
            log.exception("could not build the %s runner: %s stays in the loop", name, self.in_loop)
            with self._lock:
                self._building.discard(name)
                self.build_error = f"{name}: {type(exc).__name__}: {exc}"
                if self._asked.controller == name:
                    self._asked.controller = self.in_loop
            return
        with self._lock:
            self._building.discard(name)
            if self._optical_gains is not None:
                _offer_optical_gains(runner, *self._optical_gains)
            self._runners[name] = runner
            self._due = True

    def _record(self, **changes: Any) -> None:
        with self._lock:
            for k, v in changes.items():
                setattr(self._asked, k, v)
            self._due = True

    def _runner_names(self) -> str:
        return ", ".join(self._runners)

    def state(self) -> dict[str, Any]:
        """The control state (ControlReply.state): the controller in the loop and asked for, the
        operator's settings (asked: in effect from the next boundary), the policy and episode."""
        with self._lock:
            a = dataclasses.replace(self._asked)
            building = ", ".join(sorted(self._building))
            pending = self._due
        p = self._po4ao
        return {"controller": self.in_loop, "controller_requested": a.controller, "gain": a.gain, "leak": a.leak,
                "hold": a.hold, "warmup_requested": a.warmup or bool(p is not None and p.restart_due),
                "policy_version": int(self.policy_version), "episode": int(self.episode), "phase": self.phase,
                "answering": self.controller, "pending": pending, "building": building, "learning": self.learning,
                "po4ao_version": int(p.policy_version) if p is not None else 0,
                "waiting_version": int(p.waiting_version) if p is not None else 0,
                "switches": self.switches, "build_error": self.build_error}


def _offer_optical_gains(runner: Runner, frame: int, gains: np.ndarray) -> None:
    """To a runner that compensates its measurements for the optical gains (the linear baselines)."""
    compensation = getattr(runner, "optical_gains", None)
    if isinstance(compensation, OpticalGainCompensation):
        compensation.offer(frame, gains)


def _number(value: Any, what: str) -> float:
    """A request's value as a finite float, else refused ('value')."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ControlRefused("value", f"{what} {value!r} is not a number") from None
    if not math.isfinite(v):
        raise ControlRefused("value", f"{what} {v!r} is not finite")
    return v


__all__ = ["BOUNDARY", "Settings", "SwitchingRunner"]
