"""Summarise a ``python -X importtime`` table: the top-level packages whose modules took
longest, by the modules' own (self) time, so that nothing is counted twice.

    python tools/realcan/importtime-top.py OUT/importtime-node.txt [N]
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path


def top_packages(path: Path) -> tuple[float, Counter]:
    """(total seconds, top-level package → seconds of its modules' self time) of the table
    at ``path``."""
    per: Counter = Counter()
    for line in path.read_text().splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        self_us, _cumulative_us, name = line.removeprefix("import time:").split("|")
        per[name.strip().split(".")[0]] += int(self_us) / 1e6
    return sum(per.values()), per


def main(argv: list[str]) -> int:
    if not argv:
        print("usage: importtime-top.py IMPORTTIME_FILE [N]", file=sys.stderr)
        return 2
    total_s, per = top_packages(Path(argv[0]))
    print(f"{argv[0]}: {total_s:.1f} s of imports")
    for name, seconds in per.most_common(int(argv[1]) if len(argv) > 1 else 12):
        print(f"  {seconds:8.2f} s  {name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
