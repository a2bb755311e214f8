"""The ``dcmg`` entry point: subcommands, error reporting and exit status."""

from __future__ import annotations

import subprocess
import sys

import pytest

from dcmg.cli import main
from dcmg.errors import GridConfigError


def test_grid_check_default(capsys):
    assert main(["grid", "check"]) == 0
    out = capsys.readouterr().out
    assert "ok: grid 'paper_4dg': 4 DGs, 4 lines, physically connected" in out


def test_grid_show_prints_tables(capsys):
    assert main(["grid", "show", "builtin:meshed_6dg"]) == 0
    out = capsys.readouterr().out
    for heading in ("DGs", "Loads (ZIP, at each PCC)", "Lines", "Physical topology", "Design options"):
        assert heading in out
    assert "DG2: DG1, DG3, DG5" in out


def test_grid_list(capsys):
    assert main(["grid", "list"]) == 0
    assert "builtin:paper_4dg" in capsys.readouterr().out


def test_bad_file_gives_error_line_and_status_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[voltage]\nreference_V = 48\nmin_V = 45\nmax_V = 50\n', encoding="utf-8")
    assert main(["grid", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: invalid microgrid description")
    assert "dg: missing required field" in err


def test_debug_shows_the_exception(tmp_path):
    with pytest.raises(GridConfigError):
        main(["--debug", "grid", "check", str(tmp_path / "missing.toml")])


def test_console_script_runs_as_a_process():
    proc = subprocess.run(
        [sys.executable, "-m", "dcmg", "grid", "check"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "ok: grid 'paper_4dg'" in proc.stdout
