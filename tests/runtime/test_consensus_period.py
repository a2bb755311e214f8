"""Issue #16: the sharing layer is certified over a range of consensus periods, not only the
designed one — a lockstep run of the nodes with the consensus period of their gain files
changed (the designed 10 ms → 20 ms, the slow end of the range) still regulates and shares."""

from __future__ import annotations

import shutil

from dcmg.contract.gainfile import decode, encode
from dcmg.runtime.launcher import run_microgrid
from dcmg.runtime.run_result import tolerance_violations
from dcmg.simulation.metrics import compute_metrics

SCENARIO = """name = "two_steps"
description = "the constant-current loads in at 1 s, the impedance loads out at 2 s; 3 s"
duration_s = 3.0

[initial]
Z = 1.0
I = 0.0
P = 0.0

[[event]]
t_s = 1.0
I = 1.0

[[event]]
t_s = 2.0
Z = 0.0
"""


def _with_consensus_period(src, dst, factor: int) -> float:
    """Copies the gain files with their consensus period × ``factor`` (the stale-link
    timeout kept at three periods, as the designer writes it); returns the new period [s]."""
    shutil.copytree(src, dst)
    for path in sorted(dst.glob("node*.json")):
        gains = decode(path.read_bytes())
        period_s = gains.timing.consensus_period_s * factor
        timing = gains.timing.model_copy(update={"consensus_period_s": period_s})
        timeouts = gains.timeouts.model_copy(update={"stale_link_s": 3 * period_s})
        path.write_bytes(encode(gains.model_copy(update={"timing": timing, "timeouts": timeouts})))
    return period_s


def test_a_lockstep_run_at_twice_the_designed_consensus_period_stays_regulated(default_gains_dir, tmp_path):
    period_s = _with_consensus_period(default_gains_dir, tmp_path / "gains", 2)
    assert period_s == 0.02
    scenario = tmp_path / "two_steps.toml"
    scenario.write_text(SCENARIO, encoding="utf-8")
    run = run_microgrid(
        grid_spec=None, gains_dir=tmp_path / "gains", scenario=str(scenario), run_dir=tmp_path / "r"
    )
    assert tolerance_violations(run) == () and run.plant.missed_commands == 0
    for n in run.nodes:  # each node published at the new period: 3000 ticks / 20
        assert abs(n.counters["consensus_sent"] - run.plant.ticks / 20) <= 2, n
    metrics = compute_metrics(run)
    assert len(metrics.windows) == 3
    for w in metrics.windows:
        assert w.sharing_spread < 0.01, w.label
        assert all(d.steady_error_V < 0.05 for d in w.dgs), w.label
