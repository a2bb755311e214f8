"""UDS security access (0x27) of one node: seed, key check, attempt counter and delay timer.

The counter and the delay timer run on a wall-clock monotonic time base (never the plant's
tick, which a spoofed measurement could move) and are written to the parameter store on
every change, so restarting the node neither resets the counter nor lifts a lockout. A
record that cannot be read counts as a lockout: a damaged or planted file buys an
attacker nothing. A lockout read back is never longer than one delay from now, so a
monotonic clock that restarted with the machine cannot lock the node out for longer.
"""

from __future__ import annotations

import hmac
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from dcmg.contract.uds import SEED_BYTES, access_key
from dcmg.firmware_sim.hal import ParameterStore

MAX_RECORD_BYTES = 256


class Verdict(Enum):
    """Outcome of one key check."""

    GRANTED = "granted"
    WRONG = "wrong key"
    EXCEEDED = "wrong key, attempts exceeded: delay timer started"
    NO_SEED = "no seed requested"


@dataclass(frozen=True)
class AccessRecord:
    """What survives a restart: wrong keys since the last success, end of the delay [s]."""

    failed: int = 0
    locked_until_s: float = float("-inf")

    def encode(self) -> bytes:
        until = self.locked_until_s if self.locked_until_s != float("-inf") else None
        return json.dumps({"failed": self.failed, "locked_until_s": until}).encode("ascii")


def read_record(data: bytes | None, now_s: float, delay_s: float, max_attempts: int) -> AccessRecord:
    """The persisted record; a missing one is fresh, an unreadable one is a lockout."""
    if data is None:
        return AccessRecord()
    try:
        if len(data) > MAX_RECORD_BYTES:
            raise ValueError(len(data))
        raw = json.loads(data.decode("ascii"))
        failed, until = int(raw["failed"]), raw["locked_until_s"]
        until = float("-inf") if until is None else float(until)
        if not (0 <= failed <= max_attempts) or until != until:  # NaN: unreadable
            raise ValueError(failed, until)
    except (ValueError, TypeError, KeyError, UnicodeDecodeError, OverflowError):
        return AccessRecord(max_attempts, now_s + delay_s)
    return AccessRecord(failed, min(until, now_s + delay_s))


class SecurityAccess:
    """Seed/key exchange for one node's UDS ``key`` (:func:`dcmg.contract.uds.node_key`).

    ``wall`` is the monotonic wall clock [s] (injected so tests advance it by hand);
    ``max_attempts`` wrong keys in a row start a delay of ``delay_s``.
    """

    def __init__(
        self,
        key: bytes,
        store: ParameterStore | None,
        wall: Callable[[], float],
        max_attempts: int = 3,
        delay_s: float = 10.0,
    ) -> None:
        self.key, self.store, self.wall = key, store, wall
        self.max_attempts, self.delay_s = max_attempts, delay_s
        data = store.read() if store is not None else None
        self.record = read_record(data, wall(), delay_s, max_attempts)
        self._seed = b""
        self.wrong_keys = 0

    def delay_remaining_s(self) -> float:
        """Seconds until the delay timer expires (0 when it is not running)."""
        return max(0.0, self.record.locked_until_s - self.wall())

    def new_seed(self) -> bytes:
        self._seed = os.urandom(SEED_BYTES)
        return self._seed

    def forget_seed(self) -> None:
        self._seed = b""

    def check(self, key: bytes) -> Verdict:
        """Check ``key`` against the last seed (used once), counting a wrong one."""
        if not self._seed:
            return Verdict.NO_SEED
        ok = hmac.compare_digest(key, access_key(self.key, self._seed))
        self._seed = b""
        if ok:
            self._save(AccessRecord())
            return Verdict.GRANTED
        self.wrong_keys += 1
        failed = self.record.failed + 1
        if failed >= self.max_attempts:
            self._save(AccessRecord(0, self.wall() + self.delay_s))
            return Verdict.EXCEEDED
        self._save(AccessRecord(failed, self.record.locked_until_s))
        return Verdict.WRONG

    def _save(self, record: AccessRecord) -> None:
        if record != self.record and self.store is not None:
            self.store.write(record.encode())
        self.record = record
