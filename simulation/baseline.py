"""Parameters of the droop + distributed secondary baseline for a grid (see
:mod:`dcmg.firmware_sim.droop_law` for the law and how it is scaled)."""

from __future__ import annotations

import math

from dcmg.contract.gainfile import GainSet
from dcmg.firmware_sim.control_law import LawParams
from dcmg.firmware_sim.droop_law import DroopParams
from dcmg.physics.grid import Grid

DROOP_SHARE = 0.05
"""Droop at rated current, as a share of V_ref."""
SECONDARY = (0.5, 30.0)
"""Secondary PI (k_p on the restoration term, k_i [1/s]) on volts; the authors print (5, 30)."""
START_S = 1.0
"""The secondary layer is switched on at this time [s] (the authors' choice)."""


def ring_order(grid: Grid) -> list[int]:
    """DG ids by their angle around the centroid of the DG positions (by id without positions)."""
    pos = [d.position for d in grid.dg]
    if any(p is None for p in pos):
        return sorted(d.id for d in grid.dg)
    cx = sum(p[0] for p in pos) / len(pos)  # type: ignore[index]
    cy = sum(p[1] for p in pos) / len(pos)  # type: ignore[index]
    angle = {d.id: math.atan2(p[1] - cy, p[0] - cx) for d, p in zip(grid.dg, pos, strict=True)}  # type: ignore[index]
    return sorted(angle, key=angle.__getitem__)


def droop_params(grid: Grid, gains: tuple[GainSet, ...]) -> list[DroopParams]:
    """One parameter set per DG, in grid order."""
    ring = ring_order(grid)
    out = []
    for d, g in zip(grid.dg, gains, strict=True):
        k = ring.index(d.id)
        neighbours = {ring[(k - 1) % len(ring)], ring[(k + 1) % len(ring)]} - {d.id}
        op = g.operating_point
        out.append(
            DroopParams(
                local=LawParams.from_gains(g),
                droop_ohm=DROOP_SHARE * op.V_ref_V / op.rated_current_A,
                secondary_kp=SECONDARY[0],
                secondary_ki_per_s=SECONDARY[1],
                consensus_period_s=g.timing.consensus_period_s,
                ring=tuple(sorted(neighbours)),
            )
        )
    return out
