"""The gain files of a run: one verified gain set per DG, and the control period they share.

The plant and the nodes must tick with the same period; the nodes take it from their gain
files, so the plant takes it from the same files (and the grid file must agree).
"""

from __future__ import annotations

from pathlib import Path

from dcmg.contract.gainfile import GainSet, decode
from dcmg.errors import DcmgError
from dcmg.physics.grid import Grid, grid_hash


class GainMismatch(DcmgError, ValueError):
    """The gain files disagree with each other or with the grid file."""


def load_gain_dir(grid: Grid, folder: str | Path) -> tuple[GainSet, ...]:
    """One verified gain set per DG of ``grid`` (grid order) from ``folder/node<N>.json``."""
    folder = Path(folder)
    h = grid_hash(grid)
    out = []
    for d in grid.dg:
        path = folder / f"node{d.id}.json"
        try:
            data = path.read_bytes()
        except FileNotFoundError as exc:
            raise DcmgError(f"gains: {path} not found (run dcmg design first)") from exc
        out.append(decode(data, node_id=d.id, grid_hash=h))
    return tuple(out)


def control_period_s(grid: Grid, gains: tuple[GainSet, ...]) -> float:
    """The control period [s] every gain file carries, checked against the grid file.

    Raises
    ------
    GainMismatch
        Naming the node whose gain file differs, the expected and the found period.
    """
    if not gains:
        raise GainMismatch(f"gains: expected one gain file per DG of grid {grid.name!r}, found none")
    first = gains[0]
    period = first.timing.control_period_s
    for g in gains[1:]:
        if g.timing.control_period_s != period:
            raise GainMismatch(
                f"gains: node {g.node_id}'s control period: expected {period:g} s "
                f"(as node {first.node_id}'s gain file), found {g.timing.control_period_s:g} s"
            )
    if grid.design.control_period_s != period:
        raise GainMismatch(
            f"gains: node {first.node_id}'s control period: expected {grid.design.control_period_s:g} s "
            f"(the grid file's [design] control_period_s), found {period:g} s"
        )
    return period
