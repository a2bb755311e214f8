"""The designer's self-check: its solver's answers against its own builders' matrices.

Every stage already refuses a solver answer its assembled matrix does not confirm (the
local LMI in :func:`dcmg.design.local._certify_anti_windup`, the network LMI in
:func:`dcmg.design.network_lmi.design_global`, the layer's storage in
:func:`dcmg.design.secondary.riccati_storage`); this module runs those re-checks again on a
finished :class:`DesignResult` and reports them as :class:`Check` rows. They evaluate the
very builders the solver used, so they catch a solver's inaccuracy or a design result edited
after the fact, never a modelling error in a builder: that is the independent
certificate's job (:mod:`dcmg.simulation.certificate`), which shares none of this code.
"""

from __future__ import annotations

import numpy as np

from dcmg.design.certificate import Check, check
from dcmg.design.lines import line_lmi_matrix
from dcmg.design.local import local_lmi_violation
from dcmg.design.network_lmi import global_lmi_matrix
from dcmg.design.pipeline import DesignResult
from dcmg.design.secondary import SecondaryDesign, certificate_matrix


def self_check(result: DesignResult) -> tuple[Check, ...]:
    """The builders' matrices at the design's values: local LMIs (with the designer's
    margins), line LMIs, the network LMI or the whole-network certificate, the layer's LMI."""
    rows = [
        check(
            f"{p.name}: local LMI λ_max (designer's matrix)",
            local_lmi_violation(p, d, result.local_options),
            0.0,
            "<",
        )
        for p, d in zip(result.plants, result.local, strict=True)
    ]
    for k, (ln, ind) in enumerate(zip(result.grid.line, result.lines, strict=True)):
        lam = float(np.linalg.eigvalsh(line_lmi_matrix(ln.R_ohm, ln.L_H, ind)).min())
        rows.append(check(f"line {k + 1} ({ln.name}): line LMI λ_min (designer's matrix)", lam, -1e-12, ">="))
    whole = result.global_design.whole_network
    if whole is None:
        M = global_lmi_matrix(result.network, result.global_options, result.global_design)
        rows.append(
            check("network LMI λ_min (designer's matrix)", float(np.linalg.eigvalsh(M).min()), 0.0, ">")
        )
    else:
        rows.append(_storage_lmi("whole-network LMI λ_max (designer's matrix)", whole))
    if result.secondary is not None:
        rows.append(_storage_lmi("sharing layer: network LMI λ_max (designer's matrix)", result.secondary))
    return tuple(rows)


def _storage_lmi(name: str, design: SecondaryDesign) -> Check:
    M = certificate_matrix(design)
    return check(name, float(np.linalg.eigvalsh((M + M.T) / 2).max()), 0.0, "<")
