"""The actor's CPU placement: one pinned core, real-time priority where permitted, one torch thread
(built on `po4ao.common.service.affinity`, which the learner uses too)."""

from __future__ import annotations

import sys

from po4ao.common.service.affinity import pin_to_cpu, single_torch_thread, try_realtime_priority

__all__ = ["place_actor", "GIL_SWITCH_S", "LOOP_PRIORITY"]

GIL_SWITCH_S = 100e-6
"""The actor's GIL switch interval [s] (Python's default: 5 ms). The loop thread preempts the
background threads (weights building, replay encoding) on the core, but then waits for the GIL
that one of them holds: at most this long (a waiter asks for the GIL after one interval), instead
of up to 5 ms, i.e. several frames at 500 Hz."""

LOOP_PRIORITY = 10
"""SCHED_FIFO priority of the actor's loop thread; its Zenoh threads run one above (see `place_actor`)."""


def place_actor(cpu: int | None, realtime: bool = True) -> dict:
    """Pin to `cpu` (None: no pinning), ask for SCHED_FIFO, set torch to one thread, shorten the
    GIL switch interval (GIL_SWITCH_S).

    Called before the Zenoh session opens: the priority asked is LOOP_PRIORITY + 1, which Zenoh's
    threads inherit; once the session is open the actor lowers its loop thread to LOOP_PRIORITY
    (`lower_this_thread`), so that they preempt it.

    Returns what was obtained: {'cpus': [...], 'realtime': bool}. Raises AffinityError for a core
    that does not exist or is not available.
    """
    cpus = pin_to_cpu(cpu)
    rt = try_realtime_priority(LOOP_PRIORITY + 1) if realtime else False
    single_torch_thread()
    sys.setswitchinterval(GIL_SWITCH_S)
    return {"cpus": cpus, "realtime": rt}
