"""The operating point: reference voltages V_r and sharing ratio I_s (Th. "Equilibrium").

The paper's problem is

    min  α_V ‖V_r − V̄_r‖² + α_I I_s
    s.t. P_n 1 I_s − (𝓑R⁻¹𝓑ᵀ + Y_L) V_r = Ī_L + diag(V_r)⁻¹ P_L
         V_min ≤ V_r ≤ V_max,   0 ≤ I_s ≤ 1,   V_t^min ≤ V_r + R_t P_n 1 I_s ≤ V_t^max

It has N equations in N + 1 unknowns, so the feasible set is a curve parametrised by I_s.
For fixed I_s the equation F(V) = (Lap + Y_L)V + Ī_L + P_L/V − P_n I_s = 0 is solved by
Newton's method with the analytic Jacobian J = Lap + Y_L − diag(P_L/V²), started from the
CPL-free (linear, hence convex) solution and continued in the CPL power (homotopy), so the
high-voltage branch is followed. J is a non-singular M-matrix on that branch, so J⁻¹ ≥ 0
and every V_k, and every VSC command V_r,k + R_t,k P_n,k I_s, increases with I_s: each
bound turns into one bound on I_s. The problem reduces to a bounded scalar minimisation
over the interval of admissible I_s, with every constraint honoured exactly.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq, minimize_scalar

from dcmg.errors import InfeasibleOperatingPoint
from dcmg.physics.model import FloatArray, GridArrays

_NEWTON_TOL_A = 1e-11
_HOMOTOPY_STEPS = (0.25, 0.5, 0.75, 1.0)


@dataclass(frozen=True)
class OperatingPoint:
    """The designed equilibrium of the microgrid (all vectors in matrix order)."""

    V_ref_V: FloatArray
    """Reference (and equilibrium) PCC voltages V_r [V]."""
    sharing_ratio: float
    """I_s: the common per-unit loading I_t,i / P_n,i (dimensionless, in [0, 1])."""
    I_t_A: FloatArray
    """Equilibrium converter currents I_tE = P_n I_s [A]."""
    I_line_A: FloatArray
    """Equilibrium line currents R⁻¹𝓑ᵀV_r [A]."""
    u_S_V: FloatArray
    """Steady-state VSC commands u_S = V_r + R_t P_n I_s [V]."""
    headroom_low_V: FloatArray
    """u_S − V_t^min [V]."""
    headroom_high_V: FloatArray
    """V_t^max − u_S [V]."""
    residual_A: float
    """max |KCL residual| of the equality constraint at the returned point [A]."""
    objective: float
    sharing_interval: tuple[float, float]
    """The admissible interval of I_s under all bounds."""
    interval_limits: tuple[str, str]
    """The constraints that set the lower and the upper end of ``sharing_interval``."""


def solve_voltages(grid: GridArrays, sharing_ratio: float, v_guess: FloatArray | None = None) -> FloatArray:
    """PCC voltages [V] at which every DG injects P_n,i · I_s, for the given loads.

    Raises
    ------
    InfeasibleOperatingPoint
        When Newton's method finds no positive solution on the high-voltage branch (the CPL
        is too large for this injection: voltage collapse).
    """
    lap = grid.laplacian_S()
    G = lap + np.diag(grid.Y_load_S)
    inject = grid.rated_current_A * sharing_ratio - grid.I_load_A
    if v_guess is None:
        steps = _HOMOTOPY_STEPS if np.any(grid.P_load_W > 0) else (1.0,)
        try:
            v = np.linalg.solve(G, inject)  # CPL-free solution (P_L = 0)
        except np.linalg.LinAlgError:
            # No impedance load: the CPL-free problem leaves the voltage level free, so
            # Newton starts at the reference level with the CPLs in full.
            if not np.any(grid.P_load_W > 0):
                raise InfeasibleOperatingPoint(
                    "with neither impedance nor constant-power loads KCL does not fix the voltages"
                ) from None
            v = np.full(grid.n_dg, float(np.mean(grid.V_ref_V)))
            steps = (1.0,)
    else:
        v = np.asarray(v_guess, dtype=float).copy()
        steps = (1.0,)
    if np.any(v <= 0):
        v = np.full_like(v, max(float(np.mean(grid.V_ref_V)), 1.0))
    for lam in steps:
        v = _newton(G, inject, lam * grid.P_load_W, v, sharing_ratio)
    return v


def _newton(
    G: FloatArray, inject: FloatArray, P: FloatArray, v: FloatArray, sharing_ratio: float
) -> FloatArray:
    for _ in range(40):
        F = G @ v + P / v - inject
        if np.max(np.abs(F)) < _NEWTON_TOL_A:
            return v
        J = G - np.diag(P / v**2)
        try:
            step = np.linalg.solve(J, F)
        except np.linalg.LinAlgError as exc:
            raise InfeasibleOperatingPoint(
                f"voltage collapse at I_s = {sharing_ratio:.4f}: the load-flow Jacobian is singular"
            ) from exc
        # Damped step keeping every voltage positive.
        t = 1.0
        while np.any(v - t * step <= 0.05 * v):
            t *= 0.5
            if t < 1e-3:
                raise InfeasibleOperatingPoint(
                    f"no operating point on the high-voltage branch at I_s = {sharing_ratio:.4f}: "
                    "Newton's iterates are driven towards zero voltage (CPL too large)"
                )
        v = v - t * step
    F = G @ v + P / v - inject
    if np.max(np.abs(F)) < 1e-8 and np.all(v > 0):
        return v
    raise InfeasibleOperatingPoint(
        f"no operating point on the high-voltage branch at I_s = {sharing_ratio:.4f} "
        f"(Newton did not converge, residual {np.max(np.abs(F)):.3g} A): CPL too large"
    )


def _existence_bound(curve: _VoltageCurve, lower_margins, hi: float) -> float:
    """Smallest I_s with a load flow, or any solvable I_s where a lower bound binds already.

    Bisection on the monotone predicate "solvable"; it stops early once a solvable point
    violates a rising bound, since the bound search above then takes over.
    """
    a, b = 0.0, hi
    while b - a > 1e-12:
        mid = 0.5 * (a + b)
        if curve.solvable(mid):
            if np.min(lower_margins(mid)) < 0:
                return mid
            b = mid
        else:
            a = mid
    return b


class _VoltageCurve:
    """V(I_s) along the high-voltage branch, memoised and warm-started from the nearest
    solved point, so the many evaluations of the bound search cost one Newton step or two."""

    def __init__(self, grid: GridArrays) -> None:
        self.grid = grid
        self._solved: dict[float, FloatArray] = {}

    def __call__(self, s: float) -> FloatArray:
        s = float(s)
        if s in self._solved:
            return self._solved[s]
        guess = None
        if self._solved:
            near = min(self._solved, key=lambda t: abs(t - s))
            if abs(near - s) < 0.05:
                guess = self._solved[near]
        try:
            v = solve_voltages(self.grid, s, guess)
        except InfeasibleOperatingPoint:
            if guess is None:
                raise
            v = solve_voltages(self.grid, s)
        self._solved[s] = v
        return v

    def solvable(self, s: float) -> bool:
        try:
            self(s)
        except InfeasibleOperatingPoint:
            return False
        return True


def solve_operating_point(
    grid: GridArrays,
    v_min_V: float,
    v_max_V: float,
    weight_voltage: float = 1.0,
    weight_sharing: float = 1e-3,
    dg_names: tuple[str, ...] | None = None,
    sharing_exponent: float = 1.0,
) -> OperatingPoint:
    """Solve Th. "Equilibrium" for the grid's current loads (objective term α_I I_s^e,
    e = ``sharing_exponent``: 1 as printed, 2 in the authors' scripts).

    Parameters
    ----------
    grid
        Vectorised grid; its loads (``Y_load_S``, ``I_load_A``, ``P_load_W``) are the ones
        the operating point must carry, so the same call serves re-dispatch after a load
        change. ``V_ref_V`` holds the desired references V̄_r [V].
    v_min_V, v_max_V
        The allowed PCC voltage band [V].
    weight_voltage, weight_sharing
        α_V [1/V²] and α_I of the objective.
    dg_names
        Names used in error messages (default: "DG at index k").

    Raises
    ------
    InfeasibleOperatingPoint
        Naming the binding constraint(s) when no I_s satisfies every bound.
    """
    names = dg_names or tuple(f"DG at index {k + 1}" for k in range(grid.n_dg))
    if not np.any(grid.Y_load_S > 0) and not np.any(grid.P_load_W > 0):
        return _current_loads_only(grid, v_min_V, v_max_V, weight_voltage, weight_sharing, names)
    if np.any(grid.Y_load_S < grid.P_load_W / v_min_V**2):
        # Some CPL outweighs its impedance load: the load-flow Jacobian is no longer an
        # M-matrix, voltages need not rise with I_s, and the bracketing argument fails.
        return _generic(grid, v_min_V, v_max_V, weight_voltage, weight_sharing)
    curve = _VoltageCurve(grid)
    band = _BandMargins(grid, curve, v_min_V, v_max_V, names)
    lo, hi, lo_why, hi_why = _admissible_interval(curve, band)

    def objective(s: float) -> float:
        return float(
            weight_voltage * np.sum((curve(s) - grid.V_ref_V) ** 2) + weight_sharing * s**sharing_exponent
        )

    s_opt = _minimise_on(objective, lo, hi)
    # at an end of the interval a bound binds: keep the voltages it was checked on (a cold
    # Newton start converges elsewhere within its tolerance and may break it by picovolts)
    at_end = curve(s_opt) if s_opt in (lo, hi) else None
    return _finish(grid, s_opt, objective(s_opt), (lo, hi), (lo_why, hi_why), at_end)


class _BandMargins:
    """The voltage-band and VSC-command margins along the curve V(I_s), with their names."""

    def __init__(
        self,
        grid: GridArrays,
        curve: _VoltageCurve,
        v_min_V: float,
        v_max_V: float,
        names: tuple[str, ...],
    ) -> None:
        self.grid = grid
        self.curve = curve
        self.v_min_V = v_min_V
        self.v_max_V = v_max_V
        self.names = names
        self.Rt_Pn = grid.R_t_ohm * grid.rated_current_A

    def lower(self, s: float) -> FloatArray:
        """Margins of the bounds that rise with I_s: V ≥ V_min, command ≥ V_t^min."""
        v = self.curve(s)
        return np.concatenate([v - self.v_min_V, v + self.Rt_Pn * s - self.grid.vsc_min_V])

    def upper(self, s: float) -> FloatArray:
        """Margins of the bounds that fall with I_s: V ≤ V_max, command ≤ V_t^max."""
        v = self.curve(s)
        return np.concatenate([self.v_max_V - v, self.grid.vsc_max_V - v - self.Rt_Pn * s])

    def lower_name(self, j: int) -> str:
        k = j % self.grid.n_dg
        return (
            f"{self.names[k]}: V_r ≥ {self.v_min_V:g} V"
            if j < self.grid.n_dg
            else (f"{self.names[k]}: VSC command ≥ {self.grid.vsc_min_V[k]:g} V")
        )

    def upper_name(self, j: int) -> str:
        k = j % self.grid.n_dg
        return (
            f"{self.names[k]}: V_r ≤ {self.v_max_V:g} V"
            if j < self.grid.n_dg
            else (f"{self.names[k]}: VSC command ≤ {self.grid.vsc_max_V[k]:g} V")
        )


def _admissible_interval(curve: _VoltageCurve, band: _BandMargins) -> tuple[float, float, str, str]:
    """The interval [lo, hi] of sharing ratios meeting every bound, and what binds each end.

    Raises
    ------
    InfeasibleOperatingPoint
        Naming the binding constraint(s) when the interval is empty.
    """
    lo, lo_why = 0.0, "I_s ≥ 0"
    hi, hi_why = 1.0, "I_s ≤ 1"
    if not curve.solvable(hi):
        raise InfeasibleOperatingPoint(
            "the loads exceed what the DGs can carry at full rating (I_s ≤ 1): no load flow exists "
            "even with every DG at its rated current"
        )
    if not curve.solvable(lo):
        lo, lo_why = (
            _existence_bound(curve, band.lower, hi),
            ("existence of a load flow (the CPLs collapse the voltage below it)"),
        )
    lo, lo_why = _raise_lower_end(band, lo, lo_why, hi)
    hi, hi_why = _lower_upper_end(band, lo, lo_why, hi, hi_why)
    return lo, hi, lo_why, hi_why


def _raise_lower_end(band: _BandMargins, lo: float, lo_why: str, hi: float) -> tuple[float, str]:
    """Move lo up to where the rising bounds hold; raise if they fail even at hi."""
    low_at_hi = band.lower(hi)
    if np.min(low_at_hi) < 0:
        j = int(np.argmin(low_at_hi))
        raise InfeasibleOperatingPoint(
            f"no admissible sharing ratio: {band.lower_name(j)} cannot hold even at I_s = 1 "
            f"(short by {-low_at_hi[j]:.4g} V)"
        )
    if np.min(band.lower(lo)) < 0:
        margin = lambda s: float(np.min(band.lower(s)))  # noqa: E731 - the root and its nudge
        lo = _inside(margin, brentq(margin, lo, hi, xtol=1e-14), hi)
        lo_why = band.lower_name(int(np.argmin(np.abs(band.lower(lo)))))
    return lo, lo_why


def _inside(margin, s: float, toward: float) -> float:
    """``s`` (a root of ``margin``) moved toward ``toward`` until ``margin(s) ≥ 0``: the
    root's rounding may leave a bound broken by picovolts (measured: V_r 2.9e-12 V below
    V_min on a generated 16-DG grid), and the interval's end must meet every bound."""
    step = max(abs(toward - s) * 1e-15, 1e-300)
    while margin(s) < 0.0 and s != toward:
        s = min(s + step, toward) if toward > s else max(s - step, toward)
        step *= 2.0
    return s


def _lower_upper_end(band: _BandMargins, lo: float, lo_why: str, hi: float, hi_why: str) -> tuple[float, str]:
    """Move hi down to where the falling bounds hold; raise if they fail even at lo."""
    up_at_lo = band.upper(lo)
    if np.min(up_at_lo) < 0:
        j = int(np.argmin(up_at_lo))
        raise InfeasibleOperatingPoint(
            f"no admissible sharing ratio: {band.upper_name(j)} conflicts with {lo_why} "
            f"(at the smallest admissible I_s = {lo:.5f} it is exceeded by {-up_at_lo[j]:.4g} V)"
        )
    if np.min(band.upper(hi)) < 0:
        margin = lambda s: float(np.min(band.upper(s)))  # noqa: E731 - the root and its nudge
        hi = _inside(margin, brentq(margin, lo, hi, xtol=1e-14), lo)
        hi_why = band.upper_name(int(np.argmin(np.abs(band.upper(hi)))))
    return hi, hi_why


def _minimise_on(objective: Callable[[float], float], lo: float, hi: float) -> float:
    """The minimiser of the objective on [lo, hi], ends included."""
    s_opt = lo
    if hi - lo > 1e-12:
        res = minimize_scalar(objective, bounds=(lo, hi), method="bounded", options={"xatol": 1e-12})
        candidates = [float(res.x), lo, hi]  # the bounded method never evaluates the ends
        s_opt = min(candidates, key=objective)
    return s_opt


def _generic(
    grid: GridArrays, v_min_V: float, v_max_V: float, weight_voltage: float, weight_sharing: float
) -> OperatingPoint:
    """The NLP of Th. Equilibrium solved directly (SLSQP over V_r and I_s) — the fallback
    when CPLs dominate the impedance loads."""
    from scipy.optimize import minimize

    N = grid.n_dg
    G = grid.laplacian_S() + np.diag(grid.Y_load_S)
    Rt_Pn = grid.R_t_ohm * grid.rated_current_A

    def eq(z):
        v, s = z[:N], z[N]
        return grid.rated_current_A * s - G @ v - grid.I_load_A - grid.P_load_W / v

    def eq_jac(z):
        v = z[:N]
        return np.hstack([-(G - np.diag(grid.P_load_W / v**2)), grid.rated_current_A[:, None]])

    def ineq(z):
        v, s = z[:N], z[N]
        u = v + Rt_Pn * s
        return np.concatenate([u - grid.vsc_min_V, grid.vsc_max_V - u])

    def obj(z):
        return float(weight_voltage * np.sum((z[:N] - grid.V_ref_V) ** 2) + weight_sharing * z[N])

    s0 = float((np.sum(grid.I_load_A) + np.sum(grid.P_load_W / grid.V_ref_V)) / np.sum(grid.rated_current_A))
    z0 = np.r_[grid.V_ref_V, min(max(s0, 0.0), 1.0)]
    res = minimize(
        obj,
        z0,
        method="SLSQP",
        constraints=[{"type": "eq", "fun": eq, "jac": eq_jac}, {"type": "ineq", "fun": ineq}],
        bounds=[(v_min_V, v_max_V)] * N + [(0.0, 1.0)],
        options={"ftol": 1e-12, "maxiter": 500},
    )
    residual = float(np.max(np.abs(eq(res.x))))
    if residual > 1e-6:
        raise InfeasibleOperatingPoint(
            f"no operating point found (CPL-dominated loads; SLSQP: {res.message}; KCL residual {residual:.3g} A)"
        )
    v, s = res.x[:N], float(res.x[N])
    return _finish(grid, s, obj(res.x), (s, s), ("generic NLP", "generic NLP"), v)


def _current_loads_only(
    grid: GridArrays, v_min_V: float, v_max_V: float, weight_voltage: float, weight_sharing: float, names
) -> OperatingPoint:
    """Only constant-current loads: KCL fixes I_s = Σ Ī_L / Σ P_n but not the voltage level,
    which the objective then sets: the voltages closest to V̄_r (the Laplacian's
    pseudo-inverse solution, shifted along 1)."""
    s_balance = float(np.sum(grid.I_load_A) / np.sum(grid.rated_current_A))
    if not 0.0 <= s_balance <= 1.0:
        raise InfeasibleOperatingPoint(
            f"the constant-current loads need I_s = {s_balance:.4f}, outside [0, 1] (DG ratings too small)"
        )
    lap = grid.laplacian_S()
    rhs = grid.rated_current_A * s_balance - grid.I_load_A
    x = np.linalg.lstsq(lap, rhs, rcond=None)[0]
    x -= x.mean()
    V = x + np.mean(grid.V_ref_V)
    u = V + grid.R_t_ohm * grid.rated_current_A * s_balance
    for k in range(grid.n_dg):
        if not v_min_V <= V[k] <= v_max_V:
            raise InfeasibleOperatingPoint(
                f"{names[k]}: V_r = {V[k]:.4g} V outside [{v_min_V:g}, {v_max_V:g}] V"
            )
        if not grid.vsc_min_V[k] <= u[k] <= grid.vsc_max_V[k]:
            raise InfeasibleOperatingPoint(f"{names[k]}: VSC command {u[k]:.4g} V outside its limits")
    objective = float(weight_voltage * np.sum((V - grid.V_ref_V) ** 2) + weight_sharing * s_balance)
    return _finish(
        grid,
        s_balance,
        objective,
        (s_balance, s_balance),
        ("KCL with current loads only", "KCL with current loads only"),
        V,
    )


def _finish(
    grid: GridArrays,
    s: float,
    objective: float,
    interval: tuple[float, float],
    binding: tuple[str, str],
    voltages: FloatArray | None = None,
) -> OperatingPoint:
    v = solve_voltages(grid, s) if voltages is None else voltages
    G = grid.laplacian_S() + np.diag(grid.Y_load_S)
    residual = G @ v + grid.I_load_A + grid.P_load_W / v - grid.rated_current_A * s
    I_t = grid.rated_current_A * s
    u_S = v + grid.R_t_ohm * I_t
    return OperatingPoint(
        V_ref_V=v,
        sharing_ratio=float(s),
        I_t_A=I_t,
        I_line_A=(grid.incidence.T @ v) / grid.R_line_ohm,
        u_S_V=u_S,
        headroom_low_V=u_S - grid.vsc_min_V,
        headroom_high_V=grid.vsc_max_V - u_S,
        residual_A=float(np.max(np.abs(residual))),
        objective=float(objective),
        sharing_interval=interval,
        interval_limits=binding,
    )
