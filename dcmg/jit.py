"""The compiler of the hot numerical kernels (control law, plant sub-steps, quantiser).

numba compiles each kernel to machine code at its first call and caches the result next to
the source (``cache=True``), so later processes — every node of a run — load it in
milliseconds. Kernels are plain Python on floats and NumPy arrays: with
``NUMBA_DISABLE_JIT=1`` they run as written, which is how to step through one in a
debugger. No fast-math: the compiled code rounds exactly as the written expression does.
"""

from __future__ import annotations

from numba import njit

jit = njit(cache=True, nogil=True)
