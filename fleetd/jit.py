"""One way to compile a kernel with numba: cached on disk when it can be, in memory otherwise.

Used by the compiled S2 tick (:mod:`fleetd.control.compiled`), the map's kernels
(:mod:`fleetd.gridmap_kernels`) and the map's planner (:mod:`fleetd.control.gridplan`).
Importing this module does not import numba (the drivers' config check never needs it).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any


def enabled() -> bool:
    """Whether the compiled paths are on: ``FLEETD_JIT`` is not ``0`` in the environment."""
    return os.environ.get("FLEETD_JIT", "1") != "0"


def njit(signature: str | None = None) -> Callable[[Any], Any]:
    """``numba.njit`` (``nogil``, numpy's error model) with a cache on disk when writable.

    With a ``signature`` the function is compiled (or loaded from the cache) when its module is
    imported, and a call with other argument types is an error rather than a compile in the
    control loop. Without, it is compiled into its callers, and on a first direct call.
    """
    import numba

    def deco(fn: Any) -> Any:
        try:
            return numba.njit(signature, cache=True, error_model="numpy", nogil=True)(fn)
        except RuntimeError:  # no writable cache locator: compile in memory
            return numba.njit(signature, error_model="numpy", nogil=True)(fn)

    return deco


__all__ = ["enabled", "njit"]
