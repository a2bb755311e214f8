"""End to end: node processes boot without gains, ``dcmg deploy`` loads signed gains over
the loopback bus with the installation secret, ``dcmg nodes`` shows them ready with the
deployed gain set; ``dcmg deploy`` refuses what it must before touching the bus."""

from __future__ import annotations

import json
import subprocess
import sys

from dcmg.cli import main
from dcmg.contract.gainfile import decode, encode, short_checksum
from dcmg.contract.signing import load_signing_key, load_trust_key
from tests.contract.test_gain_signing import rechecksummed
from tests.firmware_sim.conftest import make_gains
from tests.harness import WAIT_S


def test_deploy_to_node_processes_booted_without_gains(hub, tmp_path, capsys):
    secret, key, design = tmp_path / "secret", tmp_path / "designer.key", tmp_path / "design"
    assert main(["secret", "new", str(secret)]) == 0
    assert main(["secret", "signing-key", str(key)]) == 0
    assert (
        main(["design", "--out", str(design), "--samples", "1000", "--quiet", "--signing-key", str(key)]) == 0
    )
    assert (design / "trust.pub").read_bytes() == (tmp_path / "designer.key.pub").read_bytes()
    trust = load_trust_key(design / "trust.pub")
    keys = ["--secret-file", str(secret), "--trust", str(design / "trust.pub")]
    bus = ["--interface", "dcmg-loopback", "--channel", hub.channel]
    procs = []
    try:
        for i in (1, 2, 3, 4):
            argv = [
                sys.executable,
                "-m",
                "dcmg",
                "node",
                "--id",
                str(i),
                "--gains",
                str(tmp_path / f"flash{i}.json"),
            ]
            procs.append(
                subprocess.Popen(
                    [*argv, *keys, *bus], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
                )
            )
        for p in procs:
            assert "WAITING_FOR_GAINS" in p.stdout.readline()
        capsys.readouterr()
        assert main(["deploy", str(design), *keys, *bus]) == 0
        out = capsys.readouterr().out
        assert out.count("read back and matching") == 4
        assert main(["nodes", "--listen", "1.0", *bus]) == 0
        table = capsys.readouterr().out
        for i in (1, 2, 3, 4):
            gains = decode((design / f"node{i}.json").read_bytes(), trust=trust)
            assert f"{short_checksum(gains):08x}" in table
        assert table.count("READY") == 4
        # the flash files now hold exactly the deployed, signed gain sets
        for i in (1, 2, 3, 4):
            assert (tmp_path / f"flash{i}.json").read_bytes() == (design / f"node{i}.json").read_bytes()
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=WAIT_S)  # only bounds a hang: a healthy node exits at once
    assert all(p.returncode == 0 for p in procs)


def test_deploy_names_a_corrupt_file_before_touching_the_bus(tmp_path, capsys):
    bad = tmp_path / "node1.json"
    bad.write_bytes(b'{"schema": "dcmg-gains/2"}')
    assert main(["deploy", str(bad), "--interface", "virtual"]) == 2
    assert f"error: deploy: {bad}: gain file: missing sha256 field" in capsys.readouterr().err


def test_deploy_refuses_an_edited_file_when_it_trusts_the_designer(tmp_path, capsys):

    key = tmp_path / "designer.key"
    assert main(["secret", "signing-key", str(key)]) == 0
    raw = json.loads(encode(make_gains(neighbours=()), load_signing_key(key)))
    raw["controller"]["k_V"] = -5.0
    edited = tmp_path / "node1.json"
    edited.write_bytes(rechecksummed(raw))
    capsys.readouterr()
    assert main(["deploy", str(edited), "--trust", f"{key}.pub", "--interface", "virtual"]) == 2
    assert "does not verify" in capsys.readouterr().err
    unsigned = tmp_path / "unsigned" / "node1.json"
    unsigned.parent.mkdir()
    unsigned.write_bytes(encode(make_gains(neighbours=())))
    assert main(["deploy", str(unsigned), "--trust", f"{key}.pub", "--interface", "virtual"]) == 2
    assert "unsigned, expected a signature" in capsys.readouterr().err


def test_deploy_needs_the_installation_secret(tmp_path, capsys, monkeypatch):

    monkeypatch.delenv("DCMG_SECRET_FILE", raising=False)
    good = tmp_path / "node1.json"
    good.write_bytes(encode(make_gains(neighbours=())))
    assert main(["deploy", str(good), "--interface", "virtual"]) == 2
    err = capsys.readouterr().err
    assert (
        "error: deploy: expected the installation secret (--secret-file or $DCMG_SECRET_FILE), found neither"
        in err
    )
