"""dcmg.design.lapack: SciPy's DGEEV / DGEES + DTRSEN called with the GIL released give
what numpy.linalg.eigvals and scipy.linalg.schur(sort="lhp") give."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from dcmg.design.lapack import LapackError, eigenvalues, schur_stable_first


@pytest.mark.parametrize("n", [1, 2, 7, 60, 250])
def test_eigenvalues_match_numpy(n):
    M = np.random.default_rng(n).standard_normal((n, n)) * np.logspace(0, 4, n)  # columns over 4 decades
    ours, ref = np.sort_complex(eigenvalues(M)), np.sort_complex(np.linalg.eigvals(M))
    np.testing.assert_allclose(ours, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


@pytest.mark.parametrize("n", [1, 2, 9, 80, 240])
def test_the_ordered_schur_form_is_scipys(n):
    """Same library, same routines: the same T, Z and count, bit for bit."""
    H = np.random.default_rng(100 + n).standard_normal((n, n))
    T, Z, k = schur_stable_first(H)
    T_ref, Z_ref, k_ref = scipy.linalg.schur(H, sort="lhp")
    assert k == k_ref
    np.testing.assert_array_equal(T, T_ref)
    np.testing.assert_array_equal(Z, Z_ref)
    np.testing.assert_allclose(Z @ T @ Z.T, H, atol=1e-11 * n)
    assert np.all(np.linalg.eigvals(T[:k, :k]).real < 0) and np.all(np.linalg.eigvals(T[k:, k:]).real >= 0)


def test_bad_input_is_refused_naming_what_was_found():
    with pytest.raises(LapackError, match="expected finite entries, found 1 NaN"):
        eigenvalues(np.array([[1.0, np.nan], [0.0, 1.0]]))
    with pytest.raises(ValueError, match=r"expected a square matrix, found shape \(2, 3\)"):
        schur_stable_first(np.zeros((2, 3)))
    assert eigenvalues(np.zeros((0, 0))).size == 0 and schur_stable_first(np.zeros((0, 0)))[2] == 0
