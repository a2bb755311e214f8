"""``dcmg design --method paper``: run the printed method and report where and why it fails."""

from __future__ import annotations

import json
from pathlib import Path

from dcmg.atomic import write_atomic
from dcmg.design.paper import PaperReport
from dcmg.design.paper import run_paper as run_printed
from dcmg.errors import CertificateError
from dcmg.physics.grid import Grid


def render(report: PaperReport) -> str:
    rows = [f"{'stage':<7} {'item':<24} {'solver':<11} {'status':<22} λ_min at returned point"]
    for o in report.outcomes:
        eig = "—" if o.min_eig is None else f"{o.min_eig:.4g}"
        rows.append(f"{o.stage:<7} {o.item:<24} {o.solver:<11} {o.status:<22} {eig}")
    if report.gamma_with_slack is not None:
        rows.append(
            f"global γ reported with slack: {report.gamma_with_slack:.4g}; λ_min(W) without slack: {report.min_eig_W:.4g}"
        )
    rows.append("why:")
    rows += [f"  - {e}" for e in report.explanation]
    return "\n".join(rows)


def run_paper(grid: Grid, out: Path, solver: str, progress) -> int:
    solvers = ("CLARABEL", "SCS") if solver.upper() == "CLARABEL" else (solver.upper(),)
    report = run_printed(grid, solvers=solvers)
    progress("paper method", 1, 1)
    text = render(report)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    data = {
        "method": "paper",
        "certified": report.certified,
        "outcomes": [o.__dict__ for o in report.outcomes],
        "gamma_with_slack": report.gamma_with_slack,
        "min_eig_W": report.min_eig_W,
        "explanation": list(report.explanation),
    }
    write_atomic(out / "paper_report.json", (json.dumps(data, indent=2) + "\n").encode())
    if not report.certified:
        raise CertificateError(
            "the paper's method as printed produced no certified design (stage failures above); no gain files written"
        )
    return 0  # pragma: no cover - the printed method has never certified a realistic grid
