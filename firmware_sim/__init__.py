"""Embedded-style DG controller nodes: HAL seams (bus, clock, parameter store), the control
law, the state machine and the gain store."""
