"""The host runner's health semantics are Compose's: an unhealthy service is marked, not
stopped; only a dependent still waiting for it to be healthy makes ``up`` fail."""

from __future__ import annotations

import pytest

from tests.runtime.compose_host import ComposeError, Stack

FILE = """
services:
  a:
    entrypoint: ["sh", "-c", "exec sleep 60"]
    volumes: ["./out:/out"]
    healthcheck:
      test: ["CMD-SHELL", "{check}"]
      interval: 50ms
      retries: 2
  b:
    depends_on:
      a:
        condition: service_healthy
    volumes: ["./out:/out"]
    entrypoint: ["sh", "-c", "{b}"]
"""


def _stack(tmp_path, check: str, b: str) -> Stack:
    (tmp_path / "out").mkdir()
    compose = tmp_path / "docker-compose.yml"
    compose.write_text(FILE.format(check=check, b=b), encoding="utf-8")
    return Stack(compose, tmp_path, {})


def test_a_dependency_that_never_gets_healthy_fails_up_naming_it(tmp_path):
    stack = _stack(tmp_path, "false", "true")
    with pytest.raises(ComposeError, match="service b: dependency a is unhealthy"):
        stack.up(exit_code_from="b", timeout_s=120)
    assert "b" not in stack.procs


def test_a_service_that_turns_unhealthy_once_its_dependents_run_is_only_marked(tmp_path):
    # a is healthy until b has started (b makes a's check fail from then on); b exits 0
    # once a's log holds three failed checks (the runner had taken in two, a's retries, before
    # it started the third): up returns b's status instead of failing on a.
    log = tmp_path / "logs" / "a.health.log"
    check = "test ! -f /out/b-ran"  # passes from a's very first check, however slow a starts
    b = f"touch /out/b-ran && until [ $(grep -c 'status 1' {log}) -ge 3 ]; do sleep 0.05; done"
    stack = _stack(tmp_path, check, b)
    assert stack.up(exit_code_from="b", timeout_s=120) == 0
    assert stack.procs["a"].unhealthy
    assert "status 0" in log.read_text()  # it was healthy first: b started
