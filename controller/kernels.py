"""The compiled tick: how every per-tick computation is compiled, once, for the live loop and the batch engine.

A *kernel* is a function written in the part of Python that numba compiles — floats, ints, bools,
float64/int64 numpy arrays indexed by the layout constants of its module, `math` functions — with no
objects, dicts, callbacks or allocation. The Python classes (`AssistController`, `TorqueLimiter`,
`OscillationMonitor`, `hwio.sim.SimBike`) keep their state in such arrays and call the kernels for
their per-tick numerics; the batch engine (`hwio.batch`) calls the same kernels from one compiled
loop. So there is one tick implementation, and the live loop runs the compiled code too.

`kernel(signature)` compiles eagerly (at import, so no tick ever waits for the compiler) in numba's
nopython mode without fast-math: IEEE-754 double arithmetic in source order, no reassociation and no
fused multiply–add, so the compiled kernel gives the same bits as its pure-Python form, which stays
reachable as `.py_func` (the tests compare the two bit for bit). Python's error model is kept (a
division by zero raises ZeroDivisionError in both forms).

**Cache.** The machine code is cached on disk as numba's `cache=True` does (`__pycache__` beside the
sources, numba's user-wide cache directory where that is read-only, or NUMBA_CACHE_DIR): the first
import on a fresh checkout compiles (tens of seconds on the 2-core machine), every later import and
every process — the loop process included — loads it. numba checks a cached function only against
its own source file, so a kernel whose callee (in another file) changed would load stale code; here
the stamp every cached kernel is checked against also covers every kernel source of the project
(`KERNEL_SOURCES_DIGEST`), so an edit of any of them recompiles them all. (This sets the cache object
numba's `enable_caching` would set, `Dispatcher._cache`: tied to numba's internals, checked against
numba 0.68.)

Conventions in kernel bodies: `min`/`max` of Python are written out as comparisons (`b if b > a
else a` is Python's max(a, b), NaN included); Python's round() as np.rint (both round half to even;
np.rint has no integer overflow).
"""

from __future__ import annotations

import hashlib
import inspect
from pathlib import Path
from typing import Any
from collections.abc import Callable

import numba
from numba.core.caching import (
    CompileResultCacheImpl,
    FunctionCache,
    InTreeCacheLocator,
    UserProvidedCacheLocator,
    UserWideCacheLocator,
)

from controller.conditions import torque_chirp

KERNEL_MARKER = b"@kernel("


def sources_digest(root: Path, functions: tuple[Callable[..., Any], ...] = ()) -> str:
    """SHA-256 over the kernel sources under `root` — every .py file of controller/ and hwio/ with a
    `@kernel(` decoration (read as files; nothing is imported) — and the source of `functions`
    (plain functions compiled here, whose files change for other reasons)."""
    digest = hashlib.sha256()
    for path in sorted([*root.glob("controller/*.py"), *root.glob("hwio/*.py")]):
        text = path.read_bytes()
        if KERNEL_MARKER in text:
            digest.update(path.relative_to(root).as_posix().encode() + b"\0" + text + b"\0")
    for function in functions:
        digest.update(inspect.getsource(function).encode() + b"\0")
    return digest.hexdigest()


KERNEL_SOURCES_DIGEST = sources_digest(Path(__file__).resolve().parents[1], (torque_chirp,))


class _StampedByAllKernelSources:
    """Mixin for numba's cache locators: the source stamp also holds KERNEL_SOURCES_DIGEST."""

    def get_source_stamp(self) -> Any:
        # ignore[misc]: a mixin's super(); mypy cannot see the numba locator it is mixed into
        return (super().get_source_stamp(), KERNEL_SOURCES_DIGEST)  # type: ignore[misc]


class _UserProvidedLocator(_StampedByAllKernelSources, UserProvidedCacheLocator):
    pass


class _InTreeLocator(_StampedByAllKernelSources, InTreeCacheLocator):
    pass


class _UserWideLocator(_StampedByAllKernelSources, UserWideCacheLocator):
    pass


class _KernelCacheImpl(CompileResultCacheImpl):
    _locator_classes = [_UserProvidedLocator, _InTreeLocator, _UserWideLocator]


class _KernelCache(FunctionCache):
    _impl_class = _KernelCacheImpl


def kernel(signature: str) -> Callable[[Callable[..., Any]], Any]:
    """Compile a kernel (see the module docstring) for exactly `signature` (numba's type syntax)."""

    def compile_kernel(function: Callable[..., Any]) -> Any:
        # NUMBA_DISABLE_JIT=1 (debugging): the plain Python function. (numba.config sets its options
        # into the module's globals from the environment at import, out of mypy's sight.)
        if numba.config.DISABLE_JIT:  # type: ignore[attr-defined]
            return function
        dispatcher = numba.njit(nogil=True)(function)
        # what cache=True would set, with the stamp above (a private attribute, not in numba's types)
        dispatcher._cache = _KernelCache(function)  # type: ignore[attr-defined]
        dispatcher.compile(signature)
        dispatcher.disable_compile()  # this signature only, as numba.njit(signature) does
        return dispatcher

    return compile_kernel


torque_chirp_kernel = kernel("float64(float64, float64, float64, float64, float64, float64, float64)")(torque_chirp)
"""`controller.conditions.torque_chirp` compiled (the same source): the frequency-response excitation,
for the torque-chirp rider and the assist-path excitation of the batch engine. Arguments in its order:
t_s, amplitude_nm, f0_hz, f1_hz, period_s, ramp_s, amplitude_exponent."""
