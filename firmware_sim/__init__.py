"""Embedded-style DG controller nodes: HAL seams (bus, clock, parameter store), the control
law, the state machine and the gain store."""

if __name__ != "dcmg.firmware_sim":
    raise ImportError(
        f"import dcmg.firmware_sim, not {__name__}: the firmware_sim/ folder is the dcmg.firmware_sim package"
    )
