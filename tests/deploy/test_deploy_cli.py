"""End to end: node processes boot without gains, ``dcmg deploy`` loads them over the
loopback bus, ``dcmg nodes`` shows them ready with the deployed gain set."""

from __future__ import annotations

import subprocess
import sys

from dcmg.cli import main
from dcmg.contract.gainfile import decode, short_checksum


def test_deploy_to_node_processes_booted_without_gains(hub, tmp_path, capsys):
    design = tmp_path / "design"
    assert main(["design", "--out", str(design), "--samples", "1000", "--quiet"]) == 0
    procs = []
    try:
        for i in (1, 2, 3, 4):
            procs.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "dcmg",
                        "node",
                        "--id",
                        str(i),
                        "--gains",
                        str(tmp_path / f"flash{i}.json"),
                        "--interface",
                        "dcmg-loopback",
                        "--channel",
                        hub.channel,
                        "--insecure",  # UDS is under test here, not the frames' MACs
                    ],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    text=True,
                )
            )
        for p in procs:
            assert "WAITING_FOR_GAINS" in p.stdout.readline()
        bus = ["--interface", "dcmg-loopback", "--channel", hub.channel]
        assert main(["deploy", str(design), *bus]) == 0
        out = capsys.readouterr().out
        assert out.count("read back and matching") == 4
        assert main(["nodes", "--listen", "1.0", *bus]) == 0
        table = capsys.readouterr().out
        for i in (1, 2, 3, 4):
            gains = decode((design / f"node{i}.json").read_bytes())
            assert f"{short_checksum(gains):08x}" in table
        assert table.count("READY") == 4
        # the flash files now hold exactly the deployed gain sets
        for i in (1, 2, 3, 4):
            assert (tmp_path / f"flash{i}.json").read_bytes() == (design / f"node{i}.json").read_bytes()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)
    assert all(p.returncode == 0 for p in procs)


def test_deploy_names_a_corrupt_file_before_touching_the_bus(tmp_path, capsys):
    bad = tmp_path / "node1.json"
    bad.write_bytes(b'{"schema": "dcmg-gains/2"}')
    assert main(["deploy", str(bad), "--interface", "virtual"]) == 2
    assert "error: gain file: missing sha256 field" in capsys.readouterr().err
