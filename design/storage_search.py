"""A common quadratic storage for a set of discrete-time maps, by a barrier method.

Find P ≻ 0 with P − Mᵢᵀ P Mᵢ ≻ 0 for every map Mᵢ (every load corner and lost-frame block
of :mod:`dcmg.design.sampled`). The search solves the max-margin problem

    maximise s   subject to   P − Mᵢᵀ P Mᵢ ⪰ s I (i = 1 … m),   P ≻ 0,   tr P = 1

by the path-following barrier method (Boyd & Vandenberghe, ch. 11): for t growing ×8,
minimise −t s − log det P − Σᵢ log det(P − Mᵢᵀ P Mᵢ − s I) by Newton's method with the
equality tr P = 1. Any strictly feasible P scales to tr P = 1, so s* > 0 exactly when a
common storage exists; the search stops at the first iterate with s ≥ :data:`ACCEPT` whose
contraction is at most 1 − :data:`ACCEPT` (the caller checks it again), or when the
barrier's gap ν/t (ν = (m + 1) n) at a centred point proves s* < 0.

Why not cvxpy: the generic modelling layer expands each Mᵀ P M into n² rows of n(n+1)/2
coefficients (66 states: > 15 min; 129 states: 10 GB). Here the Newton system is formed
from its structure: the Hessian of −log det X(P), X = P − Mᵀ P M − s I, W = X⁻¹, is the
operator D ↦ L*(W L(D) W), L(D) = D − Mᵀ D M, which is a sum of four congruences
D ↦ Y D Yᵀ with Y ∈ {W, W Mᵀ, M W, M W Mᵀ}. In the vectorised index order (i, k) × (j, l)
each congruence is the rank-one matrix vec(Y) vec(Y)ᵀ, so all 4m + 1 of them are one
matrix product, reduced once to the n(n+1)/2 coordinates of a symmetric P. Memory is n⁴
numbers, so the search is bounded at :data:`MAX_STATES`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg import LinAlgError, LinAlgWarning, cho_factor, cho_solve, solve

from dcmg.physics.model import FloatArray

MAX_STATES = 140
"""Largest state searched: the Newton system keeps n⁴ numbers and its n(n+1)/2-square
matrix (129 states, a generated 16-DG loop: 4.1 GB resident, 406 s beside another design)."""
GROWTH = 8.0
"""Factor of t between centring steps."""
MAX_CENTRINGS = 30
MAX_NEWTON = 60
NEWTON_TOL = 1e-8
"""Centred when half the squared Newton decrement is below this."""
ACCEPT = 1e-9
"""A storage is returned only with s ≥ this and every map's contraction ≤ 1 − this: maps
sharing an eigenvalue of exactly 1 (no strict storage) reached s = 6e-18 and a contraction
of 1 − 2e-16."""


@dataclass(frozen=True)
class StorageSearch:
    """What the search found."""

    P: FloatArray | None
    """The storage (tr P = 1), or None."""
    margin: float
    """s of the last iterate (P − Mᵀ P M ⪰ s I for every map, tr P = 1)."""
    margin_bound: float
    """s + ν/t at the last centred point: when no P is returned, no common storage has a
    larger margin (< 0: none exists). With a P it is not a bound: the search returns at the
    first usable iterate, before that centring ends."""
    newton_steps: int


class _Svec:
    """Coordinates of symmetric n × n matrices: svec(X) = c ∘ X[i ≤ j], c = 1 or √2."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.iu, self.ju = np.triu_indices(n)
        self.c = np.where(self.iu == self.ju, 1.0, np.sqrt(2.0))
        f = np.where(self.iu == self.ju, 0.5, np.sqrt(0.5))
        self.F = 2.0 * np.outer(f, f)
        self._G = np.empty((n * n, n * n))
        """The congruences' sum G[(i,k),(j,l)] = Σ ± Y_ik Y_jl (kept: n⁴ numbers, made once)."""

    def vec(self, X: FloatArray) -> FloatArray:
        return self.c * X[self.iu, self.ju]

    def mat(self, x: FloatArray) -> FloatArray:
        X = np.zeros((self.n, self.n))
        X[self.iu, self.ju] = x / self.c
        return X + np.triu(X, 1).T

    def congruences(self, Y: FloatArray, signs: FloatArray) -> FloatArray:
        """The matrix of D ↦ Σ_t sign_t Y_t D Y_tᵀ in svec coordinates (``Y``: T × n × n)."""
        V = Y.reshape(len(Y), -1)
        np.matmul(V.T * signs, V, out=self._G)
        G = self._G.reshape(self.n, self.n, self.n, self.n)
        i, j = self.iu[:, None], self.ju[:, None]
        k, l = self.iu[None, :], self.ju[None, :]
        # at a = (i, j), b = (k, l): Y_ik Y_jl + Y_il Y_jk
        H = G[i, k, j, l]
        H += G[i, l, j, k]
        H *= self.F
        return H


def _posdef(X: FloatArray) -> bool:
    try:
        np.linalg.cholesky(X)
    except np.linalg.LinAlgError:
        return False
    return True


def _contraction(P: FloatArray, maps: FloatArray) -> float:
    R = np.linalg.cholesky(P).T
    Ri = np.linalg.inv(R)
    return max(float(np.linalg.norm(R @ M @ Ri, 2)) for M in maps)


class _Barrier:
    def __init__(self, maps: FloatArray) -> None:
        self.maps = maps
        self.m, self.n = maps.shape[0], maps.shape[1]
        self.sv = _Svec(self.n)
        self.eye = np.eye(self.n)
        self.signs = np.array([1.0] + [1.0, -1.0, -1.0, 1.0] * self.m)

    def slacks(self, P: FloatArray, s: float) -> list[FloatArray]:
        return [P - M.T @ P @ M - s * self.eye for M in self.maps]

    def feasible(self, P: FloatArray, s: float) -> bool:
        return _posdef(P) and all(_posdef(X) for X in self.slacks(P, s))

    def value(self, P: FloatArray, s: float, t: float) -> float:
        v = -t * s - np.linalg.slogdet(P)[1]
        return v - sum(np.linalg.slogdet(X)[1] for X in self.slacks(P, s))

    def newton(self, P: FloatArray, s: float, t: float) -> tuple[FloatArray, float, float]:
        """(ΔP, Δs, λ²) of the barrier at (P, s) with tr ΔP = 0."""
        sv, n = self.sv, self.n
        Yinv = np.linalg.inv(P)
        Yinv = (Yinv + Yinv.T) / 2
        Ys = [Yinv]
        g_P = -Yinv
        g_s = -t
        h_Ps = np.zeros((n, n))
        h_ss = 0.0
        for M, X in zip(self.maps, self.slacks(P, s), strict=True):
            W = np.linalg.inv(X)
            W = (W + W.T) / 2
            MW = M @ W
            Ys += [W, MW.T, MW, MW @ M.T]
            g_P = g_P - (W - MW @ M.T)
            g_s += float(np.trace(W))
            WW = W @ W
            h_Ps -= WW - M @ WW @ M.T
            h_ss += float(np.trace(WW))
        H = sv.congruences(np.array(Ys), self.signs)
        g, h, a = sv.vec(g_P), sv.vec(h_Ps), sv.vec(self.eye)
        rhs = np.column_stack([g, h, a])
        try:
            u, p, q = cho_solve(cho_factor(H), rhs).T
        except LinAlgError:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", LinAlgWarning)
                u, p, q = solve(H, rhs, assume_a="sym").T
        # eliminate ΔP: [h_ss − hᵀp, −hᵀq; −aᵀp, −aᵀq] [Δs; ν] = [−g_s + hᵀu; aᵀu]
        K = np.array([[h_ss - h @ p, -(h @ q)], [-(a @ p), -(a @ q)]])
        ds, nu = np.linalg.solve(K, np.array([-g_s + h @ u, a @ u]))
        x = -u - p * ds - q * nu
        return sv.mat(x), float(ds), float(-(g @ x) - g_s * ds)


def search(maps: list[FloatArray]) -> StorageSearch:
    """A common storage of ``maps`` (balanced, of equal size), or the bound that none exists."""
    stack = np.asarray(maps)
    n = stack.shape[1]
    if n > MAX_STATES:
        raise ValueError(f"storage search: {n} states, more than MAX_STATES = {MAX_STATES}")
    b = _Barrier(stack)
    P = b.eye / n
    s = min(float(np.linalg.eigvalsh(X).min()) for X in b.slacks(P, 0.0)) - 1.0 / n
    t = 1.0 / abs(s)
    nu = (b.m + 1) * n
    steps = 0
    bound = float("inf")
    for _ in range(MAX_CENTRINGS):
        centred = False
        for _ in range(MAX_NEWTON):
            dP, ds, lam2 = b.newton(P, s, t)
            steps += 1
            if lam2 / 2 < NEWTON_TOL:
                centred = True
                break
            moved = _line_search(b, P, s, t, dP, ds, lam2)
            if moved is None:  # no step decreases the barrier: numerically as centred as it gets
                break
            P, s = moved
            if s >= ACCEPT and _contraction(P, stack) <= 1.0 - ACCEPT:
                return StorageSearch(P, s, bound, steps)
        if not centred:
            break  # the gap ν/t is a bound only at a centred point
        bound = s + nu / t
        if bound < 0 or nu / t < 1e-12 * max(abs(s), 1e-300):
            break
        t *= GROWTH
    return StorageSearch(None, s, bound, steps)


def _line_search(
    b: _Barrier, P: FloatArray, s: float, t: float, dP: FloatArray, ds: float, lam2: float
) -> tuple[FloatArray, float] | None:
    """Backtracking (Armijo 1/4, halving) inside the feasible set; None when no step of at
    least 1e-12 decreases the barrier."""
    f0 = b.value(P, s, t)
    step = 1.0
    while step > 1e-12:
        Pn, sn = P + step * dP, s + step * ds
        if b.feasible(Pn, sn) and b.value(Pn, sn, t) <= f0 - 0.25 * step * lam2:
            return Pn, sn
        step /= 2
    return None
