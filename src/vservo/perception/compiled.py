"""The perception loop's compiled kernels: Numba's ``njit``, cached on disk where a folder for it is writable.

Numba keeps compiled kernels next to the source (``__pycache__``) or in the user's cache folder; where
neither can be written (a read-only install and home), ``njit(cache=True)`` refuses the function at
import. ``compiled`` then compiles it in each process instead (0.3–1 s a kernel, once).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

from numba import njit

F = TypeVar("F", bound=Callable[..., Any])


def compiled(**options: Any) -> Callable[[F], F]:
    """``numba.njit(cache=True, nogil=True, **options)``; without the on-disk cache where it has no folder."""

    def wrap(function: F) -> F:
        try:
            kernel = njit(cache=True, nogil=True, **options)(function)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            kernel = njit(nogil=True, **options)(function)
        return kernel

    return wrap
