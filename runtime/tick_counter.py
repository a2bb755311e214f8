"""The plant's current tick, shared with its supervisor through a memory-mapped file.

The launcher times process faults and injections by the simulated tick and names the tick
at which a process died. It used to count PlantSync frames for that, which made it a bus
client woken once per tick (and the hub send it a frame every tick) for a figure it reads
every 50 ms. The plant instead stores each tick it sends in an 8-byte file mapped into
memory (a store, no system call); readers map the same file and read it when they look.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import struct
from pathlib import Path

TICK_FILE = "plant.tick"
"""The counter's name in the run folder."""

_VALUE = struct.Struct("<q")


class TickCounter:
    """The writer (the plant): ``set(k)`` as each tick's frames go out."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        # made whole beside it and renamed into place: a reader never maps a file shorter
        # than the counter (reading past its end would be SIGBUS), and one still mapping an
        # earlier plant's file keeps that one
        part = self.path.with_name(self.path.name + ".part")
        part.write_bytes(_VALUE.pack(-1))
        os.replace(part, self.path)
        with self.path.open("r+b") as f:
            self._map = mmap.mmap(f.fileno(), _VALUE.size)

    def set(self, tick: int) -> None:
        _VALUE.pack_into(self._map, 0, tick)

    def close(self) -> None:
        with contextlib.suppress(ValueError, BufferError):
            self._map.close()


class TickReader:
    """A reader (the launcher): :attr:`tick` is -1 until the plant has made the file and
    sent its first tick."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._map: mmap.mmap | None = None

    @property
    def tick(self) -> int:
        if self._map is None and not self._open():
            return -1
        assert self._map is not None
        # an aligned 8-byte store is not torn on the platforms we run on; reading twice
        # until two reads agree keeps that from mattering anywhere else
        while True:
            first = _VALUE.unpack_from(self._map, 0)[0]
            if _VALUE.unpack_from(self._map, 0)[0] == first:
                return int(first)

    def _open(self) -> bool:
        try:
            with self.path.open("rb") as f:
                if f.seek(0, 2) < _VALUE.size:  # being made: not yet whole
                    return False
                self._map = mmap.mmap(f.fileno(), _VALUE.size, access=mmap.ACCESS_READ)
        except (FileNotFoundError, ValueError, OSError):
            return False
        return True

    def close(self) -> None:
        if self._map is not None:
            with contextlib.suppress(ValueError, BufferError):
                self._map.close()
            self._map = None
