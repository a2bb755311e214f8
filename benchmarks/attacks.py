"""Survival figures of the frame attacks: a no-attack lockstep run and the spoofs, replay and
flood runs of ``tests/attacks``, with the largest voltage difference to the no-attack run,
the sharing spread and what each process refused.

Run: ``python benchmarks/attacks.py`` from the repository root (about four runs of 1 s).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dcmg.cli import main as dcmg
from dcmg.runtime.run_result import RunFolder
from tests.attacks.conftest import Attacker, run_with, sharing_spread
from tests.attacks.test_frame_attacks import _floods, _replay, _spoofs


def _totals(refused: dict) -> dict[str, int]:
    return {k: (sum(v.values()) if isinstance(v, dict) else v) for k, v in refused.items() if v}


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        assert dcmg(["design", "--out", str(root / "gains"), "--samples", "2000", "--quiet"]) == 0
        base = run_with(root / "gains", root / "baseline", None)
        print(f"no attack: sharing spread {100 * sharing_spread(base):.3f} %")
        probes = {
            "spoofs": Attacker(_spoofs),
            "replay": Attacker(_replay, capture_ids=tuple(range(0x201, 0x205))),
            "floods": Attacker(_floods),
        }
        for name, att in probes.items():
            run = run_with(root / "gains", root / name, att)
            dv = float(np.abs(run.traces.V_V - base.traces.V_V).max())
            same = np.array_equal(run.traces.V_V, base.traces.V_V)
            folder = RunFolder(run.run_dir)
            plant = _totals(json.loads(folder.plant_report.read_text())["refused_frames"])
            nodes = {
                n.node_id: _totals(json.loads(folder.node_report(n.node_id).read_text())["refused_frames"])
                for n in run.nodes
            }
            lost = sum(h.dropped for h in run.hub or ())
            print(
                f"{name}: {att.sent} frames sent; max |ΔV| {dv:.4f} V (bit-identical: {same}); "
                f"spread {100 * sharing_spread(run):.3f} %; hub dropped {lost}; "
                f"plant refused {plant}; nodes refused {nodes}"
            )


if __name__ == "__main__":
    main()
