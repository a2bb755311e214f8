"""The floors of the house (.importlinter) hold, and a deliberate violation breaks them."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOORS = ("contract", "dbc", "physics", "design", "firmware_sim", "simulation", "runtime", "cli")
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT), "--config", str(cwd / ".importlinter"), "--no-cache"],
        cwd=cwd,
        capture_output=True,
        text=True,
        check=False,
    )


def _copy_tree(dest: Path) -> Path:
    """The package folders (dcmg/ with its links to the floors) and the contracts, copied."""
    for name in ("dcmg", *FLOORS):
        shutil.copytree(ROOT / name, dest / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / ".importlinter", dest / ".importlinter")
    return dest


def _append(path: Path, line: str) -> None:
    path.write_text(path.read_text(encoding="utf-8") + f"\n{line}\n", encoding="utf-8")


def test_every_floor_is_a_link_from_the_namespace() -> None:
    for floor in FLOORS:
        link = ROOT / "dcmg" / floor
        assert link.is_symlink(), f"dcmg/{floor} should link to ../{floor}"
        assert link.resolve() == (ROOT / floor).resolve()


def test_the_shipped_tree_keeps_every_contract() -> None:
    result = _lint(ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout


@pytest.mark.parametrize(
    ("module", "line", "contract"),
    [
        ("physics/plant.py", "from dcmg.design import local  # noqa", "Floors of the house"),
        ("design/local.py", "from dcmg.firmware_sim import control_law  # noqa", "Floors of the house"),
        ("contract/wire.py", "import dcmg.physics.grid  # noqa", "Floors of the house"),
        (
            "runtime/plant_process.py",
            "from dcmg.firmware_sim import hal  # noqa",
            "Runtime: nodes and designer",
        ),
        ("simulation/metrics.py", "import design.local  # noqa", "Namespace: floors only"),
        ("simulation/oracle.py", "from dcmg.design import extended  # noqa", "Oracle: shares nothing"),
        (
            "simulation/oracle.py",
            "from dcmg.physics.blocks import assemble  # noqa",
            "Oracle: shares nothing",
        ),
        (
            "simulation/certificate.py",
            "from dcmg.design.local import local_lmi_violation  # noqa",
            "Certificate: shares nothing",
        ),
        (
            "simulation/running_loop.py",
            "from dcmg.design.extended import build_extended  # noqa",
            "Certificate: shares nothing",
        ),
        (
            "design/certificate.py",
            "from dcmg.design import network_lmi  # noqa",
            "Certificate: shares nothing",
        ),
    ],
)
def test_a_deliberate_violation_breaks_its_contract(
    tmp_path: Path, module: str, line: str, contract: str
) -> None:
    tree = _copy_tree(tmp_path)
    _append(tree / module, line)
    result = _lint(tree)
    assert result.returncode != 0, result.stdout
    broken = [ln for ln in result.stdout.splitlines() if ln.rstrip().endswith("BROKEN")]
    assert any(contract in ln for ln in broken), result.stdout


def test_a_floor_imported_outside_the_namespace_refuses_to_load() -> None:
    result = subprocess.run(
        [sys.executable, "-c", "import design"], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert result.returncode != 0
    assert "import dcmg.design, not design" in result.stderr
