"""dcmg-hil: design, certify and run distributed DC-microgrid controllers over CAN.

The import namespace ``dcmg`` holds the shared core (errors, the microgrid description and
its model) and, as subpackages installed from the repository's top-level folders, the
offline designer (:mod:`dcmg.design`), the embedded-style nodes (:mod:`dcmg.firmware_sim`)
and the virtual-microgrid runtime (:mod:`dcmg.runtime`).
"""

__version__ = "0.1.0"
