"""The certificate's record: its checks and figures, and the refusal of a failed one.

The checks themselves are computed by :mod:`dcmg.simulation.certificate`, from the code
that runs and never from the designer's model builders (contract "Certificate" in
``.importlinter``). This module holds only the record, so that the gain-file export
(:mod:`dcmg.design.export`) can refuse an uncertified design without importing them. The
designer's own re-check of its solver's answers is :mod:`dcmg.design.self_check`.
"""

from __future__ import annotations

from dataclasses import dataclass

from dcmg.errors import CertificateError


@dataclass(frozen=True)
class Check:
    """One check: ``value`` compared with ``threshold`` as ``relation`` says."""

    name: str
    passed: bool
    value: float
    threshold: float
    relation: str
    detail: str = ""


@dataclass(frozen=True)
class Certificate:
    checks: tuple[Check, ...]
    slowest_pole_per_s: float
    hinf_norm: float
    gamma: float
    largest_stable_period_s: float
    worst_sampled_margin: float
    slowest_controllable_pole_per_s: float = float("nan")
    """Slowest pole with the sharing layer, line-network mesh modes apart [1/s]."""
    mesh_modes_per_s: tuple[float, ...] = ()
    """Eigenvalues of the circulating line-current modes, which no node controller moves [1/s]."""
    sharing_gamma: float = float("nan")
    sharing_sampled_decay_per_s: float = float("nan")
    model_difference: float = float("nan")
    """Largest relative difference between the designer's model and the numerical
    linearisation of the code that runs [1]."""

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def failures(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.passed)


RELATIONS = {
    "<": lambda v, t: v < t,
    "<=": lambda v, t: v <= t,
    ">": lambda v, t: v > t,
    ">=": lambda v, t: v >= t,
}


def check(name: str, value: float, threshold: float, relation: str, detail: str = "") -> Check:
    """A :class:`Check` whose verdict is ``value relation threshold``."""
    return Check(
        name, bool(RELATIONS[relation](value, threshold)), float(value), float(threshold), relation, detail
    )


def require(certificate: Certificate) -> None:
    """Raise :class:`CertificateError` listing every failed check."""
    if certificate.passed:
        return
    lines = [
        f"{c.name}: {c.value:.6g} not {c.relation} {c.threshold:.6g} {c.detail}".rstrip()
        for c in certificate.failures()
    ]
    raise CertificateError("the design failed its independent certificate:\n  - " + "\n  - ".join(lines))
