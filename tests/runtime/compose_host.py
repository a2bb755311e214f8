"""docker-compose.yml's services started as processes of this host, the way a container
engine starts them — for hosts without one (issue #20: "the compose services' own commands").

What is taken from the file, as Compose reads it: the YAML anchors and merge keys, the
interpolation of ``${VAR:-default}``/``${VAR}`` from the caller's environment (``$$`` is a
literal ``$``, left for the service's shell), each service's ``environment``, ``entrypoint``,
``depends_on`` with its conditions (``service_started``, ``service_healthy``,
``service_completed_successfully``, ``required: false``), ``healthcheck`` (``CMD-SHELL``,
``interval``, ``retries``, ``start_period``), ``restart: on-failure:N``, ``stop_signal`` and
``profiles``. What a container would give instead: every mount target (named volumes, bind
mounts, secrets under ``/run/secrets``) is a folder of ``project_dir`` written in place of
the target path in commands and environment values, and ``dcmg``/``python`` are this
interpreter's. Images, ports and networks are not emulated (``network_mode: host`` is what
the file asks for anyway).
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from dcmg.errors import DcmgError

POLL_S = 0.05
"""How often the supervisor looks at its processes [s] (an event loop, not a wait)."""
STOP_GRACE_S = 30.0
"""SIGKILL after this long without exiting once stopped [s], as ``docker compose stop``."""

_VARIABLE = re.compile(r"\$\$|\$\{([A-Za-z_]\w*)(:?-)?([^}]*)\}")


class ComposeError(DcmgError):
    """A service failed, stayed unhealthy or could not start; the message names it."""


def interpolate(text: str, env: Mapping[str, str]) -> str:
    """Compose's interpolation: ``${V}``, ``${V-d}`` (d when unset), ``${V:-d}`` (d when
    unset or empty); ``$$`` becomes a literal ``$``."""

    def value(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name, op, default = m.group(1), m.group(2), m.group(3)
        got = env.get(name)
        if (op == ":-" and not got) or (op == "-" and got is None):
            return default
        return got or ""

    return _VARIABLE.sub(value, text)


def _seconds(text: str | None, default_s: float) -> float:
    if text is None:
        return default_s
    units = {"ms": 1e-3, "s": 1.0, "m": 60.0, "h": 3600.0}
    return sum(float(n) * units[u] for n, u in re.findall(r"(\d+(?:\.\d+)?)(ms|s|m|h)", str(text)))


@dataclass(frozen=True)
class Health:
    command: str
    interval_s: float
    retries: int
    start_period_s: float
    timeout_s: float = 30.0
    """A check still running after this long is stopped and counts as failed (Compose's)."""


@dataclass(frozen=True)
class Service:
    name: str
    command: str
    """The entrypoint as one ``sh -c`` command line (an exec-form entrypoint quoted), mounts mapped."""
    env: dict[str, str]
    depends_on: dict[str, dict]
    health: Health | None
    restarts: int
    stop_signal: int
    profiles: tuple[str, ...]


@dataclass
class _Proc:
    service: Service
    popen: subprocess.Popen
    started_s: float
    restarts_left: int
    healthy: bool = False
    unhealthy: bool = False
    """Its check failed ``retries`` times in a row past the start period (Compose's
    "unhealthy": a mark on the container, not a stop)."""
    failures: int = 0
    next_check_s: float = 0.0
    check: subprocess.Popen | None = None
    check_started_s: float = 0.0
    exits: list[int] = field(default_factory=list)


class Stack:
    """The services of one compose file with their mounts under ``project_dir``."""

    def __init__(
        self,
        compose_file: Path,
        project_dir: Path,
        env: Mapping[str, str],
        profiles=(),
        image_env: Mapping[str, str] | None = None,
    ) -> None:
        """``env`` is the caller's environment, which the file is interpolated from;
        ``image_env`` what the image itself would set (a Dockerfile's ``ENV``), under each
        service's own environment."""
        from ruamel.yaml import YAML

        self.project_dir = project_dir
        self.profiles = set(profiles)
        self.spec = YAML(typ="safe").load(compose_file.read_text(encoding="utf-8"))
        self.env = dict(env)
        self.image_env = dict(image_env or {})
        self.logs = project_dir / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.services = {name: self._service(name, s) for name, s in self.spec["services"].items()}
        self.procs: dict[str, _Proc] = {}
        self.completed: set[str] = set()

    # --- reading the file ---------------------------------------------------------------
    def _mounts(self, s: dict) -> dict[str, Path]:
        mounts = {}
        for v in s.get("volumes", []):
            source, target = v.split(":")[:2]
            where = (
                self.project_dir / source if source.startswith(".") else self.project_dir / "volumes" / source
            )
            mounts[target] = where.resolve()
        for name in s.get("secrets", []):
            mounts[f"/run/secrets/{name}"] = (self.project_dir / self.spec["secrets"][name]["file"]).resolve()
        for target, where in mounts.items():
            (where.parent if target.startswith("/run/secrets/") else where).mkdir(parents=True, exist_ok=True)
        return mounts

    def _mapped(self, text: str, mounts: dict[str, Path]) -> str:
        for target in sorted(mounts, key=len, reverse=True):
            text = re.sub(rf"(?<![\w.]){re.escape(target)}(?![\w.-])", str(mounts[target]), text)
        return text

    def _service(self, name: str, s: dict) -> Service:
        mounts = self._mounts(s)
        env = {
            k: self._mapped(interpolate(str(v), self.env), mounts)
            for k, v in (s.get("environment") or {}).items()
        }
        entry = [interpolate(str(a), self.env) for a in s.get("entrypoint", [])]
        line = " ".join(entry[2:]) if entry[:2] == ["sh", "-c"] else shlex.join(entry)  # shell or exec form
        health = None
        if hc := s.get("healthcheck"):
            test = hc["test"]
            if test[0] != "CMD-SHELL":
                raise ComposeError(f"service {name}: expected a CMD-SHELL healthcheck, found {test[0]!r}")
            health = Health(
                self._mapped(interpolate(test[1], self.env), mounts),
                _seconds(hc.get("interval"), 30.0),
                int(hc.get("retries", 3)),
                _seconds(hc.get("start_period"), 0.0),
                _seconds(hc.get("timeout"), 30.0),
            )
        restart = str(s.get("restart", "no"))
        restarts = int(restart.split(":")[1]) if restart.startswith("on-failure:") else 0
        return Service(
            name=name,
            command=self._mapped(line, mounts),
            env=env,
            depends_on=dict(s.get("depends_on") or {}),
            health=health,
            restarts=restarts,
            stop_signal=signal.Signals[s.get("stop_signal", "SIGTERM")].value,
            profiles=tuple(s.get("profiles", ())),
        )

    def active(self, name: str) -> bool:
        profiles = self.services[name].profiles
        return not profiles or bool(self.profiles & set(profiles))

    # --- running ------------------------------------------------------------------------
    def _environ(self, service: Service) -> dict[str, str]:
        """What a container's process sees: the service's own environment, not the caller's
        (Compose interpolates from the caller's, it does not pass it on), with PATH and HOME
        so that this interpreter's ``dcmg`` and ``python`` run."""
        path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
        return {"PATH": path, "HOME": os.environ.get("HOME", "/root"), **self.image_env, **service.env}

    def _spawn(self, service: Service) -> subprocess.Popen:
        with (self.logs / f"{service.name}.log").open("ab") as log:  # the child keeps its own descriptor
            return subprocess.Popen(
                ["sh", "-c", service.command],
                env=self._environ(service),
                stdout=log,
                stderr=subprocess.STDOUT,
                preexec_fn=_default_signals,
            )

    def start(self, name: str) -> None:
        service = self.services[name]
        first = time.monotonic() + (service.health.interval_s if service.health else 0.0)
        self.procs[name] = _Proc(
            service, self._spawn(service), time.monotonic(), service.restarts, next_check_s=first
        )

    def tail(self, name: str, lines: int = 15) -> str:
        path = self.logs / f"{name}.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])

    def _ready(self, name: str) -> bool:
        """Whether every dependency of ``name`` meets its condition; raises when one never will."""
        for dep, cond in self.services[name].depends_on.items():
            if not self.active(dep):
                if cond.get("required", True):
                    raise ComposeError(f"service {name}: depends on {dep}, which no active profile starts")
                continue
            if not self._condition_met(name, dep, cond.get("condition", "service_started")):
                return False
        return True

    def _condition_met(self, name: str, dep: str, condition: str) -> bool:
        """Whether ``dep`` meets ``condition`` for ``name``; raises when it never will."""
        if dep in self.completed:
            if condition == "service_healthy":  # a one-shot service that ended is never healthy
                raise ComposeError(f"service {name}: waits for {dep} to be healthy, which has completed")
            return True
        proc = self.procs.get(dep)
        if proc is None:
            return False
        done = proc.popen.poll()
        if condition == "service_completed_successfully":
            if done not in (None, 0):
                raise ComposeError(f"service {name}: {dep} exited with status {done}:\n{self.tail(dep)}")
            return done == 0
        if condition == "service_healthy" and proc.unhealthy:  # `up` gives up, as Compose does
            raise ComposeError(f"service {name}: dependency {dep} is unhealthy:\n{self.health_tail(dep)}")
        return condition != "service_healthy" or proc.healthy

    def health_tail(self, name: str, lines: int = 6) -> str:
        path = self.logs / f"{name}.health.log"
        text = path.read_text(errors="replace") if path.exists() else ""
        return "\n".join(text.splitlines()[-lines:])

    def _supervise(self, proc: _Proc) -> None:
        """Restarts on failure, runs due healthchecks; raises when a service is beyond help."""
        name, code = proc.service.name, proc.popen.poll()
        if code not in (None, 0):
            proc.exits.append(code)
            if proc.restarts_left == 0:
                raise ComposeError(
                    f"service {name}: exited with status {code} ({len(proc.exits) - 1} restart(s) before):\n"
                    f"{self.tail(name)}"
                )
            proc.restarts_left -= 1
            self._stop_check(proc)  # a check of the old process says nothing of the new one
            proc.popen, proc.started_s = self._spawn(proc.service), time.monotonic()
            proc.healthy, proc.unhealthy, proc.failures = False, False, 0
            proc.next_check_s = proc.started_s + (
                proc.service.health.interval_s if proc.service.health else 0.0
            )
        self._check_health(proc)

    @staticmethod
    def _stop_check(proc: _Proc) -> None:
        if proc.check is not None:
            if proc.check.poll() is None:
                os.killpg(proc.check.pid, signal.SIGKILL)
            proc.check.wait()
            proc.check = None

    def _check_health(self, proc: _Proc) -> None:
        health, now = proc.service.health, time.monotonic()
        if health is None or proc.popen.poll() is not None:
            return
        if proc.check is not None and now - proc.check_started_s > health.timeout_s:
            # Compose stops a check that runs past its timeout, and counts a failure.
            os.killpg(proc.check.pid, signal.SIGKILL)
            proc.check.wait()
            with (self.logs / f"{proc.service.name}.health.log").open("ab") as log:
                log.write(f"status timeout (still running after {health.timeout_s:g} s)\n".encode())
        if proc.check is not None and (ok := proc.check.poll()) is not None:
            # the next check starts an interval after this one ended, as Docker schedules them
            proc.check, proc.next_check_s = None, now + health.interval_s
            proc.healthy = ok == 0
            proc.failures = (
                0 if proc.healthy else proc.failures + (now - proc.started_s > health.start_period_s)
            )
            # Compose marks the container and goes on: only a dependent still waiting for
            # it to be healthy fails (_condition_met), a running one is left alone.
            proc.unhealthy = proc.failures >= health.retries
        if proc.check is None and now >= proc.next_check_s:
            proc.check_started_s = now
            # Each check's output and status, as `docker inspect` keeps a container's
            # last health results: logs/<service>.health.log.
            with (self.logs / f"{proc.service.name}.health.log").open("ab") as log:
                log.write(f"--- check at {now - proc.started_s:.1f} s\n".encode())
                log.flush()
                proc.check = subprocess.Popen(
                    ["sh", "-c", f'{health.command}\ns=$?; echo "status $s"; exit "$s"'],
                    env=self._environ(proc.service),
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,  # its own group: a timeout stops the whole pipeline
                )

    def up(self, exit_code_from: str, timeout_s: float, completed: tuple[str, ...] = ()) -> int:
        """``docker compose up --exit-code-from``: start every active service as its
        dependencies allow, supervise, and once ``exit_code_from`` has exited stop the rest;
        returns its exit status. ``completed``: one-shot services that already ran to
        completion with status 0 (by :meth:`run`, e.g. where it is cheaper); they are not
        started again and satisfy their dependents' conditions."""
        unknown = set(completed) - set(self.services)
        if unknown:
            raise ComposeError(f"up: completed services {sorted(unknown)} are not in the file")
        if exit_code_from in completed:
            raise ComposeError(f"up: {exit_code_from} is the service to wait for, not one already completed")
        self.completed = set(completed)
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                for name in self.services:
                    startable = name not in self.procs and name not in self.completed and self.active(name)
                    if startable and self._ready(name):
                        self.start(name)
                target = self.procs.get(exit_code_from)
                if target is not None and (code := target.popen.poll()) is not None:
                    return code
                for name, proc in list(self.procs.items()):
                    if name != exit_code_from:
                        self._supervise(proc)
                if time.monotonic() > deadline:
                    raise ComposeError(f"up: {exit_code_from} had not exited after {timeout_s:g} s")
                time.sleep(POLL_S)
        finally:
            self.down()

    def run(self, name: str, timeout_s: float) -> int:
        """``docker compose run --rm``: the one service to completion; its exit status."""
        proc = self._spawn(self.services[name])
        try:
            return proc.wait(timeout=timeout_s)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()

    def down(self) -> None:
        """Stop the services as Compose does, dependents first: each wave (the services no
        other still running one depends on) gets its stop signal, then SIGKILL after the grace."""
        remaining = set(self.procs)
        while remaining:
            wave = {
                n for n in remaining if not any(n in self.services[m].depends_on for m in remaining - {n})
            }
            self._stop(wave or remaining)
            remaining -= wave or remaining

    def _stop(self, names: set[str]) -> None:
        procs = [self.procs[n] for n in names]
        for proc in procs:
            if proc.popen.poll() is None:
                proc.popen.send_signal(proc.service.stop_signal)
            if proc.check is not None and proc.check.poll() is None:
                os.killpg(proc.check.pid, signal.SIGTERM)  # the whole check pipeline, its own group
        end = time.monotonic() + STOP_GRACE_S
        for proc in procs:
            for p in (proc.popen, proc.check):
                if p is None:
                    continue
                try:
                    p.wait(timeout=max(0.0, end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    if p is proc.check:
                        os.killpg(p.pid, signal.SIGKILL)
                    else:
                        p.kill()
                    p.wait()


def _default_signals() -> None:
    """A container's first process starts with every signal at its default action; a process
    started from a background job would inherit SIGINT and SIGQUIT ignored (and python-can's
    logger, stopped by SIGINT, would never stop)."""
    for sig in (signal.SIGINT, signal.SIGQUIT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)
