"""Reproducible synthetic microgrids of any size, for scaling tests and benchmarks.

Parameters are drawn from the ranges of the paper's grid (filters, ZIP loads, ratings) and
of realistic low-voltage DC lines (0.02–0.08 Ω, about 9 mH); the physical topology is a
minimum spanning tree over random positions plus each DG's nearest extra neighbour, so it
is connected and meshed like a real feeder network.
"""

from __future__ import annotations

import numpy as np

from dcmg.errors import GridConfigError
from dcmg.physics.grid import MAX_DG_ID, Grid, Range, parse_grid

#: How many DGs a generated grid may have: at least two for a line, at most one per node id.
DG_COUNT = Range(2, MAX_DG_ID, integer=True)
#: The seeds accepted (any non-negative 63-bit integer).
SEED = Range(0, 2**63 - 1, integer=True)


def random_grid(n_dg: int, seed: int = 0, name: str | None = None) -> Grid:
    """A valid :class:`~dcmg.physics.grid.Grid` with ``n_dg`` DGs, ``n_dg`` in :data:`DG_COUNT`.

    Raises
    ------
    GridConfigError
        When ``n_dg`` or ``seed`` is outside its range.
    """
    source = f"random_grid({n_dg!r}, seed={seed!r})"
    problems = [
        f"{what}: expected {allowed.expected()}, found {value!r}"
        for what, allowed, value in (("n_dg", DG_COUNT, n_dg), ("seed", SEED, seed))
        if not allowed.contains(value)
    ]
    if problems:
        raise GridConfigError(source, problems)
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
