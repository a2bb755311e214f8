"""The compose services' own commands on the real CAN stack (issue #20): run inside the VM
(or natively) by tests/realcan/session.sh, on a project folder the host prepared.

    python -m tests.realcan.compose_run PROJECT

``docker-compose.yml`` as shipped, started by tests/runtime/compose_host.py the way a
container engine would, with the file's default environment — SocketCAN, ``vcan1`` the
microgrid bus, ``vcan0`` the HIL I/O link — except the scenario (DCMG_SCENARIO, a short
one under ./out: the default ten seconds would cost many minutes under emulation). The
one-shot ``design`` service ran on the host before the VM booted, by its own command in the
same project folder (``dcmg design`` under emulation takes minutes and touches no bus);
here it counts as completed. Exits with the plant's status; the host's tests read
PROJECT/out/compose and PROJECT/logs.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from tests.runtime.compose_host import ComposeError, Stack

UP_TIMEOUT_S = 1500.0
"""Only turns a hang into a failure; under emulation the design alone takes minutes."""

#: What the session exports for its own processes that an image would set itself: numba's
#: cache compiled on the host for a generic CPU, a writable matplotlib folder.
IMAGE_ENV = ("NUMBA_CACHE_DIR", "NUMBA_CPU_NAME", "MPLCONFIGDIR", "MPLBACKEND")


def project_stack(project: Path) -> Stack:
    """The project's stack with the compose file's default environment and the short scenario."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCMG_")}
    env["DCMG_SCENARIO"] = "/out/short.toml"
    image_env = {k: os.environ[k] for k in IMAGE_ENV if k in os.environ}
    return Stack(project / "docker-compose.yml", project, env, image_env=image_env)


def main(project: Path) -> int:
    stack = project_stack(project)
    try:
        code = stack.up(exit_code_from="plant", timeout_s=UP_TIMEOUT_S, completed=("design",))
    except ComposeError as exc:
        print(f"compose: {exc}", file=sys.stderr)
        return 3
    print(f"compose: plant exited with status {code}")
    return code


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
