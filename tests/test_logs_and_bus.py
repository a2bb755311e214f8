"""Bus-load figures, CAN log formats users already read, and the compose file."""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import can
import pytest

from dcmg.cli import main
from dcmg.contract.busload import bus_load, frame_bits
from dcmg.contract.wire import Wire

ROOT = Path(__file__).resolve().parents[1]


def test_frame_bits_by_hand():
    # 8 data bytes, 11-bit id: 64 + 47 = 111 bits, plus ⌊(34 + 64 − 1)/4⌋ = 24 stuff bits.
    assert frame_bits(8) == 135
    # DGn_Consensus (3 bytes): 24 + 47 + ⌊57/4⌋ = 85 bits.
    assert frame_bits(3) == 85
    assert frame_bits(0) == 47 + 8
    assert frame_bits(8, extended=True) == 64 + 67 + (54 + 64 - 1) // 4
    with pytest.raises(ValueError, match="expected a classic CAN DLC 0 … 8, found 9"):
        frame_bits(9)


def test_consensus_load_of_16_dgs_at_the_default_period():
    load = bus_load(Counter({"cons": 16 * 100}), {"cons": 3}, duration_s=1.0, bitrate_bps=500_000)
    assert load.load == pytest.approx(16 * 100 * 85 / 500_000)  # 27.2 %
    assert load.load <= 0.30


@pytest.fixture
def candump(tmp_path):
    wire = Wire()
    path = tmp_path / "run.log"
    with can.Logger(str(path)) as log:
        for k in range(50):
            msg = wire.encode(
                "DG1_Measurement",
                {"Voltage": 48.0 + k * 0.001, "Current": 10.0, "Tick": k},
                timestamp=100.0 + k * 0.001,
            )
            msg.channel = "hil"
            log.on_message_received(msg)
    return path


@pytest.mark.parametrize("ext", [".asc", ".blf"])
def test_conversion_to_vector_formats_keeps_every_frame(candump, tmp_path, ext):
    out = tmp_path / f"run{ext}"
    assert main(["log", "convert", str(candump), str(out)]) == 0
    original = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(candump))]
    converted = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out))]
    assert converted == original and len(original) == 50


def test_decode_prints_signals_by_name(candump, capsys):
    assert main(["log", "decode", str(candump), "--limit", "2"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].endswith("DG1_Measurement Voltage=48 Current=10 Tick=0 Mac=0")
    assert "Voltage=48.001" in out[1]


def test_plot_writes_a_png_and_names_bad_signals(candump, tmp_path, capsys):
    png = tmp_path / "v.png"
    assert main(["log", "plot", str(candump), "--signal", "DG1_Measurement.Voltage", "--out", str(png)]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["log", "plot", str(candump), "--signal", "DG1_Measurement.Volts", "--out", str(png)]) == 2
    assert "message DG1_Measurement has no signal 'Volts'" in capsys.readouterr().err


def test_compose_file_follows_the_compose_specification():
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "check_jsonschema",
            "--builtin-schema",
            "vendor.compose-spec",
            str(ROOT / "docker-compose.yml"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    text = (ROOT / "docker-compose.yml").read_text()
    for service in ("plant:", "dg1:", "dg4:", "hub:", "design:"):
        assert service in text
