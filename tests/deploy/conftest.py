"""Fixtures shared by the deployment tests: an in-process loopback hub."""

from __future__ import annotations

import threading

import pytest

from dcmg.runtime.loopback import Hub


@pytest.fixture
def hub(tmp_path):
    h = Hub(str(tmp_path / "can.sock"))
    t = threading.Thread(target=h.serve, daemon=True)
    t.start()
    yield h
    h.stop()
    t.join(timeout=5)
