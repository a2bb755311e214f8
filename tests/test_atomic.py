"""Atomic writes: whole files, with ordinary permissions."""

from __future__ import annotations

import stat

from dcmg.atomic import write_atomic


def test_an_atomic_write_replaces_the_file_whole_and_leaves_it_0644(tmp_path):
    target = tmp_path / "sub" / "report.json"
    write_atomic(target, b"old")
    write_atomic(target, b"new")
    assert target.read_bytes() == b"new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o644  # like the run's other files, not 0600
    assert [p.name for p in target.parent.iterdir()] == ["report.json"]  # no temporary left
    write_atomic(tmp_path / "private", b"x", mode=0o600)
    assert stat.S_IMODE((tmp_path / "private").stat().st_mode) == 0o600
