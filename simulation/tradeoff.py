"""The topology trade-off of the sharing layer: communication cost against the certified γ,
the slowest movable mode and a simulated sharing figure, for several cost weights in hard
and soft graph modes (pure: returns rows; the CLI writes them)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

from dcmg.design.export import gain_sets
from dcmg.design.pipeline import DesignResult, sharing_layer
from dcmg.errors import InfeasibleDesign
from dcmg.physics.grid import with_design
from dcmg.physics.scenario import Scenario
from dcmg.simulation.certificate import certify
from dcmg.simulation.metrics import compute_metrics
from dcmg.simulation.reference import SimOptions, simulate

COST_WEIGHTS = (0.0, 0.01, 0.03, 0.1, 1.0, 10.0)


@dataclass(frozen=True)
class TradeoffPoint:
    graph: str
    cost_weight: float
    links: tuple[tuple[int, int], ...]
    """DG id pairs."""
    communication_cost: float
    gamma: float
    slowest_movable_per_s: float
    worst_spread_pu: float
    """Largest end-of-window per-unit sharing spread in the scenario."""
    certified: bool
    note: str = ""


def worst_spread(result: DesignResult, scenario: Scenario, sharing: str = "design") -> float:
    certificate = certify(result, samples=20_000)
    gains = gain_sets(result, certificate)
    metrics = compute_metrics(simulate(result.grid, gains, scenario, SimOptions(sharing=sharing)))  # type: ignore[arg-type]
    return max(w.sharing_spread for w in metrics.windows)


def tradeoff(
    result: DesignResult,
    scenario: Scenario,
    weights: Sequence[float] = COST_WEIGHTS,
    graphs: Sequence[str] = ("soft", "hard"),
) -> tuple[list[TradeoffPoint], float]:
    """Every (graph, weight) point, and the spread without any communication."""
    theta = result.local_options.saturation_theta
    ids = [d.id for d in result.grid.dg]
    seen: dict[tuple, float] = {}
    points = []
    for graph in graphs:
        grid = with_design(result.grid, graph=graph)
        for w in weights:
            try:
                sec = sharing_layer(grid, result.arrays, result.plants, result.local, theta, cost_weight=w)
            except InfeasibleDesign as exc:
                points.append(
                    TradeoffPoint(
                        graph, w, (), float("nan"), float("nan"), float("nan"), float("nan"), False, str(exc)
                    )
                )
                continue
            links = tuple((ids[i], ids[j]) for i, j in sec.links)
            design = dataclasses.replace(result, grid=grid, secondary=sec)
            cert = certify(design, samples=20_000)
            if links not in seen and cert.passed:
                seen[links] = worst_spread(design, scenario)
            points.append(
                TradeoffPoint(
                    graph=graph,
                    cost_weight=w,
                    links=links,
                    communication_cost=sec.communication_cost,
                    gamma=sec.gamma,
                    slowest_movable_per_s=sec.modes.slowest_controllable_per_s,
                    worst_spread_pu=seen.get(links, float("nan")),
                    certified=cert.passed,
                )
            )
    none = worst_spread(dataclasses.replace(result, secondary=None), scenario, sharing="none")
    return points, none


def tradeoff_markdown(points: list[TradeoffPoint], no_links_spread: float, scenario: str) -> str:
    lines = [
        f"# Sharing-layer topology trade-off ({scenario})",
        "",
        f"Without communication the worst end-of-window spread is {100 * no_links_spread:.2f} %.",
        "",
        "| graph | cost weight | links | cost | γ (certified) | slowest movable mode [1/s] | worst spread | certified |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for p in points:
        links = " ".join(f"{a}–{b}" for a, b in p.links) or p.note
        lines.append(
            f"| {p.graph} | {p.cost_weight:g} | {links} | {p.communication_cost:.3f} | {p.gamma:.3f} | "
            f"{p.slowest_movable_per_s:.2f} | {100 * p.worst_spread_pu:.3f} % | {'yes' if p.certified else 'no'} |"
        )
    return "\n".join(lines) + "\n"
