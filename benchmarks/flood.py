"""Flood robustness of the loopback transport: what a logger keeps during a flood.

A flooder sends FLOOD frames of an ID nobody else accepts while a genuine sender sends
numbered frames all through it (at least GENUINE); python-can's Logger writes what it receives to a candump file.
Printed per logger kind (ordinary client, lossless tap): genuine frames in the log, flood
frames in the log and the frames the hub dropped (for every client).

    .venv/bin/python benchmarks/flood.py [FLOOD] [GENUINE]
"""

from __future__ import annotations

import sys
import tempfile
import threading
import time
from pathlib import Path

import can

from dcmg.runtime.loopback import Hub


def _run(folder: Path, lossless: bool, flood: int, genuine: int) -> dict:
    hub = Hub(str(folder / f"b{int(lossless)}.sock"))
    serving = threading.Thread(target=hub.serve, daemon=True)
    serving.start()
    tap = can.Bus(interface="dcmg-loopback", channel=hub.channel, lossless=lossless)
    flooder = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    sender = can.Bus(interface="dcmg-loopback", channel=hub.channel)
    log = folder / f"log{int(lossless)}.log"
    logger = can.Logger(str(log))
    notifier = can.Notifier([tap], [logger], timeout=0.05)
    junk = can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False)
    t = threading.Thread(target=lambda: flooder.send_many([junk] * flood))
    t.start()
    sent = 0
    while t.is_alive() or sent < genuine:  # genuine frames all through the flood
        sender.send(can.Message(arbitration_id=0x100, data=sent.to_bytes(4, "little"), is_extended_id=False))
        sent += 1
    t.join()
    tap.sync()
    end = time.monotonic() + 120
    while not tap.synced and time.monotonic() < end:
        time.sleep(0.01)
    notifier.stop()
    logger.stop()
    lines = log.read_text().splitlines()
    out = {
        "genuine_logged": sum(" 100#" in x for x in lines),
        "flood_logged": sum(" 7F0#" in x for x in lines),
        "hub_dropped": hub.dropped,
        "genuine_sent": sent,
    }
    for b in (tap, flooder, sender):
        b.shutdown()
    hub.stop()
    serving.join(timeout=10)
    return out


def main() -> None:
    flood = int(sys.argv[1]) if len(sys.argv) > 1 else 200_000
    genuine = int(sys.argv[2]) if len(sys.argv) > 2 else 5_000
    with tempfile.TemporaryDirectory(prefix="dcmg-flood-") as tmp:
        for lossless in (False, True):
            r = _run(Path(tmp), lossless, flood, genuine)
            kind = "lossless tap" if lossless else "ordinary client"
            print(
                f"{kind:16s}: {r['genuine_logged']} of {r['genuine_sent']} genuine frames logged, "
                f"{r['flood_logged']} of {flood} flood frames, hub dropped {r['hub_dropped']}"
            )


if __name__ == "__main__":
    main()
