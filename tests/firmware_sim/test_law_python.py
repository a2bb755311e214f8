"""A node runs the control law as Python (no numba in a node process); the reference
simulation runs it compiled. Both must compute the same numbers, bit for bit."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dcmg.firmware_sim.control_law import SCALARS, law_kernel, local_loop

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
positive = st.floats(min_value=1e-3, max_value=1e3, allow_nan=False, allow_infinity=False)


@st.composite
def law_inputs(draw):
    scalars = [draw(finite) for _ in SCALARS]
    scalars[3] = draw(positive)  # rated current
    scalars[8] = draw(finite)  # vsc min
    scalars[9] = scalars[8] + draw(positive)  # vsc max above it
    scalars[11] = draw(positive)  # secondary limit
    m = draw(st.integers(min_value=0, max_value=5))
    links = [(draw(finite), draw(finite), draw(finite), float(draw(st.booleans()))) for _ in range(m)]
    y_nb = [draw(finite) for _ in range(m)]
    have = [draw(st.booleans()) for _ in range(m)]
    held = [draw(st.one_of(finite, st.just(float("nan")))) for _ in range(m)]
    rest = (draw(finite), draw(st.booleans()), draw(finite), draw(finite), draw(finite), draw(finite))
    return scalars, links, y_nb, have, held, rest


@settings(max_examples=300, deadline=None)
@given(law_inputs())
def test_the_python_law_is_the_compiled_law_bit_for_bit(inputs):
    scalars, links, y_nb, have, held, (y_own, have_own, v, xi, V, I) = inputs
    held_compiled = np.zeros(len(links))
    compiled = law_kernel.compiled(
        np.array(scalars),
        np.array(links, dtype=float).reshape(len(links), 4),
        np.array(y_nb, dtype=float),
        np.array(have, dtype=np.bool_),
        np.array(held, dtype=float),
        y_own,
        have_own,
        v,
        xi,
        V,
        I,
        held_compiled,
    )
    held_python = [0.0] * len(links)
    python = law_kernel.python(
        tuple(scalars), tuple(links), y_nb, have, held, y_own, have_own, v, xi, V, I, held_python
    )
    assert [float(x).hex() for x in python] == [float(x).hex() for x in compiled]
    assert [float(x).hex() for x in held_python] == [float(x).hex() for x in held_compiled]


@settings(max_examples=100, deadline=None)
@given(law_inputs())
def test_the_python_local_loop_is_the_compiled_one_bit_for_bit(inputs):
    scalars, _links, _y, _have, _held, (delta, _h, v, u_G, V, I) = inputs
    compiled = local_loop.compiled(np.array(scalars), v, V, I, delta, u_G)
    python = local_loop.python(tuple(scalars), v, V, I, delta, u_G)
    assert [x.hex() for x in python] == [float(x).hex() for x in compiled]


def test_the_python_law_calls_no_compiled_kernel():
    assert law_kernel.python.__globals__["local_loop"] is local_loop.python
    assert law_kernel.compiled.py_func.__globals__["local_loop"] is local_loop.compiled
