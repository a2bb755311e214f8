"""The project's exception hierarchy.

Every failure the project reports on purpose is a :class:`DcmgError`. Each subclass also
inherits the builtin that matches its meaning, so callers that already catch ``ValueError``
or ``RuntimeError`` keep working. The CLI prints ``error: <message>`` for these and exits
non-zero; ``--debug`` shows the traceback.
"""

from __future__ import annotations


class DcmgError(Exception):
    """Root of every error raised on purpose by dcmg-hil."""


class GridConfigError(DcmgError, ValueError):
    """A microgrid description file is malformed or physically inconsistent.

    ``problems`` lists every problem found (one line each), so a user fixes the file in one
    pass instead of one error per run.
    """

    def __init__(self, source: str, problems: list[str]) -> None:
        self.source = source
        self.problems = list(problems)
        head = f"invalid microgrid description {source}"
        if len(self.problems) == 1:
            message = f"{head}: {self.problems[0]}"
        else:
            message = head + ":\n" + "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(message)


class EnvironmentSettingError(DcmgError, ValueError):
    """An environment variable the project reads holds a value it cannot use."""


class InfeasibleDesign(DcmgError, RuntimeError):
    """The designer found no design that satisfies the requested conditions."""


class InfeasibleOperatingPoint(InfeasibleDesign):
    """No equilibrium satisfies the voltage band, the sharing bound and the VSC limits.

    The message names the binding constraint.
    """


class CertificateError(DcmgError, RuntimeError):
    """A design failed the independent certificate; it must not be used."""


class GainFileError(DcmgError, ValueError):
    """A gain file is malformed, corrupted, or meant for another node or grid.

    ``reason`` is one of ``"format"``, ``"schema"``, ``"checksum"``, ``"signature"``,
    ``"plausibility"``, ``"node_id"``, ``"grid_hash"``: nodes map it to a fault flag, the
    deploy service to a UDS response.
    """

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(message)


class ScenarioError(DcmgError, ValueError):
    """A scenario file is malformed or does not fit the grid it is run on."""


class SecretError(DcmgError, ValueError):
    """The installation secret file is missing, malformed or readable by other users."""


class SigningKeyError(DcmgError, ValueError):
    """A gain-signing key file (private or trusted public key) is missing or malformed."""
