"""The compiler of the hot numerical kernels (control law, plant sub-steps, quantiser).

``@jit`` makes a :class:`Kernel`: numba compiles it to machine code at its first call, not
at import, so a process that never calls one (a ``dcmg node`` runs the control law as plain
Python, :attr:`Kernel.py_func`) never imports numba, scipy or LLVM. The compiled code is
cached (numba's ``cache=True``): next to the source when that folder is writable, else in
numba's user-wide cache (``~/.cache``), or where ``NUMBA_CACHE_DIR`` says, so read-only
installs cache too, and later processes load a kernel in milliseconds.

Kernels are plain Python on floats and NumPy arrays: with ``NUMBA_DISABLE_JIT=1`` they run
as written, which is how to step through one in a debugger. No fast-math: the compiled
code rounds exactly as the written expression does (tests keep a kernel's compiled and
Python results equal bit for bit).
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable
from typing import Any

OPTIONS = {"cache": True, "nogil": True}
"""numba's ``njit`` options of every kernel."""


class Kernel:
    """A numerical kernel compiled by numba at its first call.

    ``py_func`` is the function as written. A kernel calling another is compiled with that
    one as a numba dispatcher (numba types only its own functions), and run as
    :attr:`python` with that one's Python version."""

    def __init__(self, py_func: Callable[..., Any]) -> None:
        self.py_func = py_func
        self._compiled: Callable[..., Any] | None = None
        functools.update_wrapper(self, py_func)

    @property
    def compiled(self) -> Callable[..., Any]:
        """The numba dispatcher (compiled, or loaded from the cache, at the first call)."""
        if self._compiled is None:
            from numba import njit

            self._compiled = njit(**OPTIONS)(_rebound(self.py_func, "compiled"))
        return self._compiled

    @functools.cached_property
    def python(self) -> Callable[..., Any]:
        """The kernel as Python, calling the other kernels as Python too (``py_func`` alone
        would call them compiled)."""
        return _rebound(self.py_func, "python")

    def __call__(self, *args: Any) -> Any:
        return self.compiled(*args)


def _rebound(f: Callable[..., Any], version: str) -> Callable[..., Any]:
    """``f`` with every kernel it names replaced by that kernel's ``version`` (its globals as
    they are now: call this once the module is loaded)."""
    named = set(f.__code__.co_names)
    scope = {
        k: getattr(v, version) if k in named and isinstance(v, Kernel) else v
        for k, v in f.__globals__.items()
    }
    bound = types.FunctionType(f.__code__, scope, f.__name__, f.__defaults__, f.__closure__)
    bound.__qualname__, bound.__module__, bound.__doc__ = f.__qualname__, f.__module__, f.__doc__
    return bound


def jit(py_func: Callable[..., Any]) -> Kernel:
    """Decorator: ``py_func`` as a :class:`Kernel` (compiled on first call)."""
    return Kernel(py_func)
