"""Choices and help texts that several commands share, in a module that imports nothing:
``dcmg up`` must not import the plant's or the simulator's modules (scipy, matplotlib) for
a help string."""

from __future__ import annotations

MODES = ("lockstep", "realtime")
MODE_HELP = (
    "lockstep: every tick waits for every node's command (reproducible bit for bit); "
    "realtime: paced by the wall clock, late commands are counted and the last one held"
)
GAINS_HELP = "folder with the node<N>.json gain files written by dcmg design"

RT_PRIORITY_HELP = (
    "run the tick loop at this SCHED_FIFO priority, 1 … 99 (Linux; needs root, CAP_SYS_NICE or "
    "ulimit -r; default: the ordinary scheduler; docs/runtime.md)"
)
