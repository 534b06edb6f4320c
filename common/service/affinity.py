"""CPU placement of a service process: pin it to one core (the actor) or a set of cores (the
learner), ask for a real-time scheduling class, keep torch to one thread.

Shared by the actor (`po4ao.actor.placement`) and the learner (when it trains on the CPU), so the
learner never imports the actor.
"""

from __future__ import annotations

import logging
import os

log = logging.getLogger(__name__)


class AffinityError(RuntimeError):
    """The requested core cannot be used (it does not exist, or this process may not run on it)."""


def available_cpus() -> list[int]:
    """The cores this process may run on (its affinity mask), sorted."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))  # pragma: no cover - not Linux


def _ranges(cpus: list[int]) -> str:
    """'0-3,6' for [0, 1, 2, 3, 6]."""
    out: list[str] = []
    start: int | None = None
    prev = -2
    for c in cpus:
        if start is None:
            start = prev = c
        elif c == prev + 1:
            prev = c
        else:
            out.append(f"{start}-{prev}" if prev != start else f"{start}")
            start = prev = c
    if start is not None:
        out.append(f"{start}-{prev}" if prev != start else f"{start}")
    return ",".join(out) or "none"


def pin_to_cpu(cpu: int | None) -> list[int]:
    """Pin this process (every thread started after the call, and the calling one) to core `cpu`.

    None: leave the affinity as it is. Returns the affinity in force afterwards. Raises
    AffinityError, naming the cores that are available, when `cpu` is not one of them.
    """
    avail = available_cpus()
    if cpu is None:
        return avail
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - not Linux
        raise AffinityError("CPU pinning needs os.sched_setaffinity (Linux)")
    if isinstance(cpu, bool) or not isinstance(cpu, int) or cpu < 0:
        raise AffinityError(f"--cpu expects a core number >= 0, got {cpu!r}; available cores: {_ranges(avail)}")
    if cpu not in avail:
        total = os.cpu_count()
        raise AffinityError(f"core {cpu} is not available to this process (available cores: {_ranges(avail)}"
                            f"{f'; the machine has {total}' if total else ''})")
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        raise AffinityError(f"cannot pin to core {cpu}: {exc} (available cores: {_ranges(avail)})") from exc
    log.info("pinned to core %d (of %s)", cpu, _ranges(avail))
    return available_cpus()


def parse_cpus(spec: int | str | None) -> list[int] | None:
    """A core set as --cpu writes it: 3, "3", "0-3", "0,2,5" or "0-1,4" -> sorted cores (None: None).

    Raises AffinityError for a malformed or negative spec (not for cores that are absent: `pin_to_cpus`)."""
    if spec is None:
        return None
    if isinstance(spec, bool):
        raise AffinityError(f"--cpu expects a core number or set (e.g. 1, 0-3, 0,2,5), got {spec!r}")
    if isinstance(spec, int):
        if spec < 0:
            raise AffinityError(f"--cpu expects core numbers >= 0, got {spec}")
        return [spec]
    cores: set[int] = set()
    try:
        for part in str(spec).replace(" ", "").split(","):
            lo, sep, hi = part.partition("-")
            a, b = int(lo), int(hi) if sep else int(lo)
            if a < 0 or b < a:
                raise ValueError(part)
            cores.update(range(a, b + 1))
    except ValueError:
        raise AffinityError(f"--cpu expects a core number or set (e.g. 1, 0-3, 0,2,5), got {spec!r}") from None
    return sorted(cores)


def pin_to_cpus(spec: int | str | None) -> list[int]:
    """Pin this process to the core set `spec` (`parse_cpus`'s forms; None: leave the affinity as it
    is). Returns the affinity in force afterwards; raises AffinityError, naming the cores that are
    available, when a core of the set is not one of them."""
    cpus = parse_cpus(spec)
    if cpus is None:
        return available_cpus()
    if len(cpus) == 1:
        return pin_to_cpu(cpus[0])
    avail = available_cpus()
    missing = [c for c in cpus if c not in avail]
    if missing:
        raise AffinityError(f"core(s) {_ranges(missing)} not available to this process (available cores: {_ranges(avail)})")
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - not Linux
        raise AffinityError("CPU pinning needs os.sched_setaffinity (Linux)")
    try:
        os.sched_setaffinity(0, set(cpus))
    except OSError as exc:
        raise AffinityError(f"cannot pin to cores {_ranges(cpus)}: {exc} (available cores: {_ranges(avail)})") from exc
    log.info("pinned to cores %s (of %s)", _ranges(cpus), _ranges(avail))
    return available_cpus()


def describe_cpus(cpus: list[int]) -> str:
    """'0-3,6' for [0, 1, 2, 3, 6] (how the logs name a core set)."""
    return _ranges(sorted(cpus))


def try_realtime_priority(priority: int = 10) -> bool:
    """Ask for SCHED_FIFO at `priority` (clamped to the allowed range); True if granted.

    Where it is not permitted (no CAP_SYS_NICE, RLIMIT_RTPRIO 0, a container), log why and go on
    with the normal scheduler: the loop still runs, only with more jitter.
    """
    if not hasattr(os, "sched_setscheduler"):  # pragma: no cover - not Linux
        log.info("real-time priority: os.sched_setscheduler is not available here; normal scheduling")
        return False
    try:
        lo, hi = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
        prio = min(max(int(priority), lo), hi)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except PermissionError as exc:
        log.info("real-time priority (SCHED_FIFO) not permitted (%s; needs CAP_SYS_NICE or an RLIMIT_RTPRIO): "
                 "normal scheduling", exc.strerror or exc)
        return False
    except OSError as exc:
        log.info("real-time priority (SCHED_FIFO) unavailable (%s): normal scheduling", exc)
        return False
    log.info("real-time priority: SCHED_FIFO %d", prio)
    return True


def lower_this_thread(priority: int) -> None:
    """Move the calling thread (only) to SCHED_FIFO `priority`, when it runs at SCHED_FIFO already.

    The loop services ask for FIFO priority + 1 before they open their Zenoh session, whose threads
    inherit it, then lower their loop thread to `priority` with this: Zenoh's threads then preempt
    the loop thread on a shared core, so a message published leaves at once (not after the
    between-frames work) and one received is taken, and timed, when it comes. At equal FIFO
    priorities a running loop thread would hold them off until it blocks."""
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:  # pragma: no cover - lowering is always permitted
        log.info("could not lower the loop thread to SCHED_FIFO %d: %s", priority, exc)


BACKGROUND_PRIORITY = 1
"""SCHED_FIFO priority of a real-time service's background threads: the lowest real-time one."""


def background_thread() -> bool:
    """Move the calling thread (only), when it runs at SCHED_FIFO, to the lowest FIFO priority
    (BACKGROUND_PRIORITY); True if it was on SCHED_FIFO.

    Every thread a real-time service starts inherits its SCHED_FIFO priority. A service's background
    work (building policy weights, encoding replay, status) must never hold off its loop thread on
    a shared core: at an equal or higher FIFO priority it runs until it blocks, and the loop thread,
    woken by the next frame, waits behind it. At the lowest FIFO priority the loop (and Zenoh's
    threads) preempt it at once, while normal processes on that core (a plant, a learner, a test
    runner) still cannot starve it: the replay and the weights keep flowing. Called first thing by
    such threads."""
    if not hasattr(os, "sched_getscheduler") or os.sched_getscheduler(0) != os.SCHED_FIFO:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(BACKGROUND_PRIORITY))
    except OSError as exc:  # pragma: no cover - lowering is always permitted
        log.info("could not lower a background thread to SCHED_FIFO %d: %s", BACKGROUND_PRIORITY, exc)
        return False
    return True


def single_torch_thread(threads: int = 1) -> None:
    """`threads` intra-op (default one) and, where still settable, one inter-op torch thread."""
    import torch

    torch.set_num_threads(threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or parallel work has started: harmless
        pass
