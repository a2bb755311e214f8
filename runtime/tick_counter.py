"""The plant's current tick, shared with its supervisor through a small file.

The launcher times process faults and injections by the simulated tick and names the tick
at which a process died. It used to count PlantSync frames for that, which made it a bus
client woken once per tick (and the hub send it a frame every tick) for a figure it reads
every 50 ms. The plant instead stores each tick it sends in an 8-byte file: mapped into
memory where the file system allows a shared mapping (a store, no system call), written
with ``pwrite`` where it does not (9p and some network file systems refuse ``mmap`` with
EINVAL). Readers map or read the same file when they look.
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
        self._fd = os.open(self.path, os.O_RDWR)
        try:
            self._map: mmap.mmap | None = mmap.mmap(self._fd, _VALUE.size)
        except OSError:  # no shared mapping on this file system: one pwrite per tick
            self._map = None

    def set(self, tick: int) -> None:
        if self._map is not None:
            _VALUE.pack_into(self._map, 0, tick)
        else:
            os.pwrite(self._fd, _VALUE.pack(tick), 0)

    def close(self) -> None:
        if self._map is not None:
            with contextlib.suppress(ValueError, BufferError):
                self._map.close()
        with contextlib.suppress(OSError):
            os.close(self._fd)


class TickReader:
    """A reader (the launcher): :attr:`tick` is -1 until the plant has made the file and
    sent its first tick."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._map: mmap.mmap | None = None
        self._fd: int | None = None

    @property
    def tick(self) -> int:
        if self._map is None and self._fd is None and not self._open():
            return -1
        # an aligned 8-byte store is not torn on the platforms we run on; reading twice
        # until two reads agree keeps that from mattering anywhere else
        while True:
            first = self._read()
            if self._read() == first:
                return first

    def _read(self) -> int:
        if self._map is not None:
            return int(_VALUE.unpack_from(self._map, 0)[0])
        assert self._fd is not None
        data = os.pread(self._fd, _VALUE.size, 0)
        return int(_VALUE.unpack(data)[0]) if len(data) == _VALUE.size else -1

    def _open(self) -> bool:
        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return False
        if os.fstat(fd).st_size < _VALUE.size:  # being made (or cut short): not yet whole
            os.close(fd)
            return False
        try:
            self._map = mmap.mmap(fd, _VALUE.size, access=mmap.ACCESS_READ)
            os.close(fd)
        except OSError:  # no shared mapping on this file system: read it
            self._fd = fd
        return True

    def close(self) -> None:
        if self._map is not None:
            with contextlib.suppress(ValueError, BufferError):
                self._map.close()
            self._map = None
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None
