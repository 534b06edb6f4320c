"""The actor's CPU placement: one pinned core, real-time priority where permitted, one torch thread.

The helpers live in `po4ao.common.affinity` (the learner uses them too); this module is the
actor's entry point to them.
"""

from __future__ import annotations

from po4ao.common.affinity import AffinityError, available_cpus, pin_to_cpu, single_torch_thread, try_realtime_priority

__all__ = ["AffinityError", "available_cpus", "pin_to_cpu", "try_realtime_priority", "place_actor"]


def place_actor(cpu: int | None, realtime: bool = True) -> dict:
    """Pin to `cpu` (None: no pinning), ask for SCHED_FIFO, set torch to one thread.

    Returns what was obtained: {'cpus': [...], 'realtime': bool}. Raises AffinityError for a core
    that does not exist or is not available.
    """
    cpus = pin_to_cpu(cpu)
    rt = try_realtime_priority() if realtime else False
    single_torch_thread()
    return {"cpus": cpus, "realtime": rt}
