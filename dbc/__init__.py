"""The wire contract: ``microgrid.dbc`` defines every CAN frame dcmg-hil sends.

Code encodes and decodes by message and signal name through :mod:`dcmg.contract.wire`; no frame
layout exists anywhere else. ``python -m dcmg.dbc.generate`` rebuilds the file from the
message templates in :mod:`dcmg.dbc.generate` (a test fails if the two drift apart).
"""

if __name__ != "dcmg.dbc":
    raise ImportError(f"import dcmg.dbc, not {__name__}: the dbc/ folder is the dcmg.dbc package")
from importlib import resources
from pathlib import Path

DBC_NAME = "microgrid.dbc"


def dbc_path() -> Path:
    """Path of the shipped DBC file."""
    return Path(str(resources.files(__name__).joinpath(DBC_NAME)))
