"""Reproducible synthetic microgrids of any size, for scaling tests, benchmarks and the corpus.

The ``meshed`` family (the default, :func:`random_grid` without options) draws from the
ranges of the paper's grid (filters, ZIP loads, ratings) and of low-voltage DC lines
(0.02–0.08 Ω, about 9 mH); its topology is a minimum spanning tree over random positions
plus each DG's nearest extra neighbour. The other families (:class:`GenerateOptions`) give
radial feeders (trees along a feeder), rings and meshes (rings with chords), lines from
1 mΩ to 2 Ω and 1 µH to 10 mH (per section of a grid of up to 8 DGs), ratings spread up to ×100 (filters scaled with the rating),
per-DG references, and VSC limits set per DG from its reference.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # imported where a grid is generated: `dcmg grid list` needs no numpy
    import numpy as np

from dcmg.errors import GridConfigError
from dcmg.physics.grid import MAX_DG_ID, Grid, Range, parse_grid

FAMILIES = ("meshed", "radial", "ring", "mesh")
"""Topology families: MST + nearest extras, a tree along a feeder, a ring, a ring with chords."""
LINE_CLASSES = {
    "lv": ((0.02, 0.08), (0.009, 0.0095)),
    "stiff": ((0.001, 0.03), (1e-6, 3e-5)),
    "cable": ((0.05, 0.5), (2e-5, 2.5e-4)),
    "long": ((0.2, 2.0), (1e-3, 1e-2)),
    "wide": ((0.001, 2.0), (1e-6, 1e-2)),
}
"""Line classes: (R range [Ω], L range [H]), drawn log-uniformly."""
RATING_SPREAD = Range(1.0, 100.0)
"""Largest over smallest DG rating."""
REFERENCE_SPREAD = Range(0.0, 0.1)
"""Per-DG references within ± this fraction of the nominal voltage."""
BAND = Range(0.01, 0.2)
"""Each DG's band: its reference ± this fraction; the grid's band holds every DG's band."""
NOMINAL_V = Range(12.0, 1500.0, "V")
VSC_HEADROOM = Range(0.05, 2.0)
"""A DG's highest VSC command: its reference × (1 + this), ±20 % per DG."""
VSC_FLOOR = Range(0.0, 0.9)
"""A DG's lowest VSC command: its reference × this."""


@dataclass(frozen=True)
class GenerateOptions:
    """The family and spreads of a generated grid (defaults: the ``meshed`` family as before)."""

    family: str = "meshed"
    lines: str = "lv"
    rating_spread: float = 1.5
    reference_spread: float = 0.0
    band: float = 0.05
    nominal_V: float = 48.0
    vsc_headroom: float = 0.25
    vsc_floor: float = 0.0

    def problems(self) -> list[str]:
        """Every option outside its range, each naming the option, the range and the value."""
        out = [
            f"{what}: expected one of {', '.join(allowed)}, found {value!r}"
            for what, allowed, value in (
                ("family", FAMILIES, self.family),
                ("lines", tuple(LINE_CLASSES), self.lines),
            )
            if value not in allowed
        ]
        ranges = (
            ("rating_spread", RATING_SPREAD, self.rating_spread),
            ("reference_spread", REFERENCE_SPREAD, self.reference_spread),
            ("band", BAND, self.band),
            ("nominal_V", NOMINAL_V, self.nominal_V),
            ("vsc_headroom", VSC_HEADROOM, self.vsc_headroom),
            ("vsc_floor", VSC_FLOOR, self.vsc_floor),
        )
        return out + [f"{w}: expected {r.expected()}, found {v!r}" for w, r, v in ranges if not r.contains(v)]


#: How many DGs a generated grid may have: at least two for a line, at most one per node id.
DG_COUNT = Range(2, MAX_DG_ID, integer=True)
#: The seeds accepted (any non-negative 63-bit integer).
SEED = Range(0, 2**63 - 1, integer=True)


def random_grid(
    n_dg: int, seed: int = 0, name: str | None = None, options: GenerateOptions | None = None
) -> Grid:
    """A valid :class:`~dcmg.physics.grid.Grid` with ``n_dg`` DGs, ``n_dg`` in :data:`DG_COUNT`.

    Raises
    ------
    GridConfigError
        When ``n_dg``, ``seed`` or an option is outside its range (every problem at once).
    """
    import numpy as np

    source = f"random_grid({n_dg!r}, seed={seed!r})"
    problems = [
        f"{what}: expected {allowed.expected()}, found {value!r}"
        for what, allowed, value in (("n_dg", DG_COUNT, n_dg), ("seed", SEED, seed))
        if not allowed.contains(value)
    ]
    problems += options.problems() if options is not None else []
    if problems:
        raise GridConfigError(source, problems)
    if options is not None and options != GenerateOptions():
        return family_grid(n_dg, seed, options, name)
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.0, 1.0, size=(n_dg, 2))
    dist = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    edges = _spanning_tree(dist)
    # one extra link per DG to its nearest non-neighbour, for meshes
    have = {frozenset(e) for e in edges}
    for i in range(n_dg):
        order = np.argsort(dist[i])
        for j in order[1:]:
            key = frozenset((i, int(j)))
            if key not in have and rng.uniform() < 0.35:
                edges.append((i, int(j)))
                have.add(key)
                break
            if key not in have:
                break
    dgs = []
    for i in range(n_dg):
        dgs.append(
            {
                "id": i + 1,
                "R_t_ohm": float(rng.uniform(0.04, 0.06)),
                "L_t_H": float(rng.uniform(0.0095, 0.012)),
                "C_t_F": float(rng.uniform(0.0018, 0.0026)),
                "rating_W": float(rng.choice([800.0, 1000.0, 1200.0])),
                "position": [float(pos[i, 0]), float(pos[i, 1])],
                "load": {
                    "R_ohm": float(rng.uniform(4.0, 6.0)),
                    "I_A": float(rng.uniform(2.0, 3.5)),
                    "P_W": float(rng.uniform(90.0, 110.0)),
                },
            }
        )
    lines = [
        {
            "from": a + 1,
            "to": b + 1,
            "R_ohm": float(rng.uniform(0.02, 0.08)),
            "L_H": float(rng.uniform(0.009, 0.0095)),
        }
        for a, b in edges
    ]
    data = {
        "name": name or f"random_{n_dg}dg_s{seed}",
        "description": f"synthetic {n_dg}-DG grid (seed {seed})",
        "voltage": {"reference_V": 48.0, "min_V": 45.6, "max_V": 50.4},
        "vsc": {"min_V": 0.0, "max_V": 60.0, "supply_V": 120.0},
        "dg": dgs,
        "line": lines,
    }
    return parse_grid(data, source)


def _spanning_tree(dist: np.ndarray) -> list[tuple[int, int]]:
    """Prim's minimum spanning tree over a dense distance matrix."""
    import numpy as np

    n = dist.shape[0]
    inside = np.zeros(n, dtype=bool)
    inside[0] = True
    best = dist[0].copy()
    parent = np.zeros(n, dtype=int)
    edges: list[tuple[int, int]] = []
    for _ in range(n - 1):
        cand = np.where(inside, np.inf, best)
        j = int(np.argmin(cand))
        edges.append((int(parent[j]), j))
        inside[j] = True
        closer = dist[j] < best
        best = np.where(closer, dist[j], best)
        parent = np.where(closer, j, parent)
    return edges


def _log_uniform(rng: np.random.Generator, lo: float, hi: float, size: int | None = None):
    import numpy as np

    return np.exp(rng.uniform(np.log(lo), np.log(hi), size))


def _positions_and_edges(family: str, n: int, rng: np.random.Generator) -> tuple[np.ndarray, list]:
    """DG positions in the unit square and the physical lines of ``family`` (connected)."""
    import numpy as np

    if family == "radial":  # DGs along a feeder, each on the tree of its nearest upstream DGs
        pos = np.column_stack([np.sort(rng.uniform(0.0, 1.0, n)), rng.normal(0.5, 0.08, n)])
        return pos, _spanning_tree(np.linalg.norm(pos[:, None] - pos[None], axis=2))
    if family in ("ring", "mesh"):
        angle = np.sort(rng.uniform(0.0, 2 * np.pi, n))
        pos = 0.5 + 0.45 * np.column_stack([np.cos(angle), np.sin(angle)])
        edges = [(k, (k + 1) % n) for k in range(n)] if n > 2 else [(0, 1)]
        if family == "mesh":
            have = {frozenset(e) for e in edges}
            chords = [(a, b) for a in range(n) for b in range(a + 2, n) if frozenset((a, b)) not in have]
            pick = rng.permutation(len(chords))[: max(1, n // 4)] if chords else []
            edges += [chords[int(k)] for k in pick]
        return pos, edges
    pos = rng.uniform(0.0, 1.0, size=(n, 2))
    edges = _spanning_tree(np.linalg.norm(pos[:, None] - pos[None], axis=2))
    have = {frozenset(e) for e in edges}
    for i in range(n):  # each DG's nearest non-neighbour, sometimes
        j = int(np.argsort(np.linalg.norm(pos - pos[i], axis=1))[1])
        if frozenset((i, j)) not in have and rng.uniform() < 0.35:
            edges.append((i, j))
            have.add(frozenset((i, j)))
    return pos, edges


def _dg(k: int, pos: np.ndarray, ref: float, rating: float, opt: GenerateOptions, rng) -> dict:
    """One DG: filters scaled with its rating and the voltage level (per-unit alike), a ZIP
    load of 50–80 % of its rated current at its reference (Z 60 %, I 20 %, P 20 %)."""
    z = (opt.nominal_V / 48.0) ** 2 * (1000.0 / rating)  # impedance base relative to 48 V, 1 kW
    total = rng.uniform(0.5, 0.8) * rating / ref
    head = opt.vsc_headroom * rng.uniform(0.8, 1.2)
    return {
        "id": k + 1,
        "R_t_ohm": float(rng.uniform(0.04, 0.06) * z),
        "L_t_H": float(rng.uniform(0.0095, 0.012) * z),
        "C_t_F": float(rng.uniform(0.0018, 0.0026) / z),
        "rating_W": float(rating),
        "reference_V": float(ref),
        "vsc_min_V": float(opt.vsc_floor * ref),
        "vsc_max_V": float(ref * (1.0 + head)),
        "position": [float(pos[k, 0]), float(pos[k, 1])],
        "load": {
            "R_ohm": float(ref / (0.6 * total)),
            "I_A": float(0.2 * total),
            "P_W": float(0.2 * total * ref),
        },
    }


def section_scale(family: str, n_dg: int) -> float:
    """Line impedances shrink with the number of sections: the line classes are for up to
    8 DGs; more DGs split the same feeder length (×8/N). Without it a
    64-DG ring or feeder has no operating point inside its band (measured: `benchmarks/corpus.py`)."""
    del family  # every family alike: meshes over the same area have shorter lines too
    return min(1.0, 8.0 / n_dg)


def family_grid(n_dg: int, seed: int, opt: GenerateOptions, name: str | None = None) -> Grid:
    """A grid of ``opt.family`` with the spreads of ``opt`` (options already validated)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    pos, edges = _positions_and_edges(opt.family, n_dg, rng)
    refs = opt.nominal_V * (1.0 + rng.uniform(-opt.reference_spread, opt.reference_spread, n_dg))
    base = 500.0 * (opt.nominal_V / 48.0)
    ratings = base * np.exp(rng.uniform(0.0, np.log(opt.rating_spread), n_dg))
    (r_lo, r_hi), (l_lo, l_hi) = LINE_CLASSES[opt.lines]
    lv = (opt.nominal_V / 48.0) ** 2 * section_scale(opt.family, n_dg)
    lines = [
        {
            "from": a + 1,
            "to": b + 1,
            "R_ohm": float(_log_uniform(rng, r_lo, r_hi) * lv),
            "L_H": float(_log_uniform(rng, l_lo, l_hi) * lv),
        }
        for a, b in edges
    ]
    source = f"random_grid({n_dg}, seed={seed}, {opt})"
    data = {
        "name": name or f"{opt.family}_{opt.lines}_{n_dg}dg_s{seed}",
        "description": f"synthetic {opt.family} {n_dg}-DG grid, {opt.lines} lines (seed {seed})",
        "voltage": {
            "reference_V": float(opt.nominal_V),
            "min_V": float(refs.min() * (1.0 - opt.band)),
            "max_V": float(refs.max() * (1.0 + opt.band)),
        },
        "vsc": {"min_V": 0.0, "max_V": float(3.0 * opt.nominal_V), "supply_V": float(3.0 * opt.nominal_V)},
        "dg": [_dg(k, pos, float(refs[k]), float(ratings[k]), opt, rng) for k in range(n_dg)],
        "line": lines,
    }
    return _with_operating_point(data, source)


LINE_HALVINGS = 6
"""How many times :func:`family_grid` halves a drawn grid's line impedances, at most, to
give it an operating point."""


def _with_operating_point(data: dict, source: str) -> Grid:
    """The grid of ``data``, its line impedances halved until its load flow with proportional
    sharing stays inside its band and VSC limits (at most :data:`LINE_HALVINGS` times; the
    description says so). A family of wide lines and narrow per-DG bands otherwise draws
    specifications no controller can meet: `benchmarks/corpus.py` meshed/wide, 16 DGs, seed
    2 — DG2's upper bound and DG9's lower bound 1.05 V apart at the smallest admissible
    sharing ratio. The draw itself is untouched, so a grid that admits one is the same grid."""
    grid = parse_grid(data, source)
    for halvings in range(1, LINE_HALVINGS + 1):
        if admits_operating_point(grid):
            break
        scale = 0.5**halvings
        lines = [ln | {"R_ohm": ln["R_ohm"] * scale, "L_H": ln["L_H"] * scale} for ln in data["line"]]
        note = f"; lines ×{scale:g} of the draw, so an operating point exists"
        grid = parse_grid(data | {"line": lines, "description": data["description"] + note}, source)
    return grid


def admits_operating_point(grid: Grid) -> bool:
    """Whether Th. "Equilibrium" has a solution for ``grid``: a load flow with proportional
    sharing inside the voltage band, each VSC command inside its limits as the wire carries
    them (:func:`~dcmg.contract.plausibility.commandable_V`)."""
    from dataclasses import replace

    import numpy as np

    from dcmg.contract.plausibility import commandable_V
    from dcmg.errors import InfeasibleOperatingPoint
    from dcmg.physics.model import grid_arrays
    from dcmg.physics.operating_point import solve_operating_point

    arrays = grid_arrays(grid)
    lo, hi = zip(*map(commandable_V, arrays.vsc_min_V, arrays.vsc_max_V), strict=True)
    arrays = replace(arrays, vsc_min_V=np.array(lo), vsc_max_V=np.array(hi))
    try:
        solve_operating_point(arrays, grid.voltage.min_V, grid.voltage.max_V)
    except InfeasibleOperatingPoint:
        return False
    return True
