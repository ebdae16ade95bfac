"""What the loop's processes ask of the OS: CPU affinity, SCHED_FIFO, locked memory.

Shared by the loop process (server/loop/process.py), the server's supervisor thread
(server/loop/client.py) and the e-stop port process (server/api/estop_port.py); imports nothing
heavy, so a small process can use it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from typing import Any

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


def configure_scheduling(rt_priority: int | None, cpu: int | None, lock_memory: bool) -> dict[str, Any]:
    """Ask the OS for what the spec wants; returns what was granted and what was refused (and why)."""
    out: dict[str, Any] = {"rt_priority": None, "cpu": None, "memory_locked": False, "refused": []}
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            out["cpu"] = cpu
        except (OSError, ValueError) as exc:
            out["refused"].append(f"CPU affinity {cpu}: {exc}")
    if rt_priority is not None:
        if set_realtime(rt_priority):
            out["rt_priority"] = rt_priority
        else:
            out["refused"].append(f"SCHED_FIFO {rt_priority}: not permitted (needs CAP_SYS_NICE or an rtprio limit)")
    if lock_memory:
        # MCL_ONFAULT locks pages as they are touched instead of faulting in every mapped page
        # now: the loop's working set (touched in its first ticks) is what must not be paged out,
        # not all of scipy's and both OpenBLAS libraries' mappings. Without it the process locked
        # 420 MB instead of ≈ 110 MB, and its death took the kernel 30–80 ms instead of 6–10 ms to
        # tear down, delaying the server's notice (benchmarks/loop_under_load.py). Kernels before
        # 4.4 refuse the flag (EINVAL): lock everything then.
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0 or libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
            out["memory_locked"] = True
        else:
            out["refused"].append(f"mlockall: {os.strerror(ctypes.get_errno())}")
    return out


def set_realtime(priority: int | None) -> bool:
    """SCHED_FIFO at `priority`, or back to normal scheduling with None; True when it took effect."""
    try:
        if priority is None:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        else:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError, ValueError):
        return False
