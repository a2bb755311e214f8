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


T0 = 1_797_000_000.123456
"""An absolute start [s since the epoch] with µs that a whole-ms format would lose."""
PERIOD_S = 1e-3
CHECKSUM = 2_617_540_123
"""A 32-bit gain checksum that %g would round (2.61754e+09)."""
#: A UDS ReadDataByIdentifier(0xD002) and its 11-byte positive response over ISO-TP: a single
#: frame, then first frame, flow control from the tester and one consecutive frame.
UDS = (
    ("DG1_DiagRequest", "03 22 d0 02 00 00 00 00"),
    ("DG1_DiagResponse", "10 0b 62 d0 02 9c 05 ab"),
    ("DG1_DiagRequest", "30 00 00 00 00 00 00 00"),
    ("DG1_DiagResponse", "21 cd ef 01 02 03 00 00"),
)


def _status(wire: Wire) -> dict:
    status = {"State": 2, "SatActive": 0, "GainVersion": 7, "GainChecksum": CHECKSUM}
    return status | {s.name: 0 for s in wire.message("DG1_Status").signals if s.name.startswith("Fault")}


def _two_bus_frames(wire: Wire) -> list[can.Message]:
    """Ticks 0 … 49 on the HIL link ("hil"), status, plant status and a UDS read on the
    microgrid bus ("can"), timestamps starting at :data:`T0`."""
    frames = []

    def add(name, signals, channel, t):
        msg = wire.encode(name, signals, timestamp=t)
        msg.channel = channel
        frames.append(msg)

    for k in range(50):
        t = T0 + k * 0.0021
        add("PlantSync", {"Tick": k, "Mode": 0, "Running": 1}, "hil", t)
        add("DG1_Measurement", {"Voltage": 48.0 + k * 0.001, "Current": 10.0, "Tick": k}, "hil", t + 1e-5)
        if k % 10 == 9:
            add("PlantStatus", {"SimTime": k * PERIOD_S, "GridHash": 1}, "can", t + 2e-5)
            add("DG1_Status", _status(wire), "can", t + 3e-5)
    for j, (name, data) in enumerate(UDS):
        msg = can.Message(
            arbitration_id=wire.frame_id(name),
            data=bytes.fromhex(data),
            is_extended_id=False,
            timestamp=T0 + 1 + j,
        )
        msg.channel = "can"
        frames.append(msg)
    return frames


@pytest.fixture
def candump(tmp_path):
    path = tmp_path / "run.log"
    with can.Logger(str(path)) as log:
        for msg in _two_bus_frames(Wire()):
            log.on_message_received(msg)
    return path


def _frames(path):
    from dcmg.runtime.log_formats import read_log

    return [(m.channel, round(m.timestamp, 6), m.arbitration_id, bytes(m.data)) for m in read_log(path)]


def test_asc_blf_log_round_trip_keeps_one_channel_per_bus_and_absolute_times(candump, tmp_path):
    original = _frames(candump)
    assert {c for c, *_ in original} == {"hil", "can"}
    chain = [tmp_path / "run.asc", tmp_path / "run.blf", tmp_path / "back.log"]
    source = candump
    for target in chain:
        assert main(["log", "convert", str(source), str(target)]) == 0
        source = target
    for path, hil, mg in zip(chain, (0, 0, "can0"), (1, 1, "can1"), strict=True):
        frames = _frames(path)
        names = {"hil": hil, "can": mg}
        assert [(names[c], t, i, d) for c, t, i, d in original] == frames, path.name


def test_csv_has_a_channel_column_and_reads_back(candump, tmp_path):
    out = tmp_path / "run.csv"
    assert main(["log", "convert", str(candump), str(out)]) == 0
    header, first = out.read_text().splitlines()[:2]
    assert header.split(",")[:2] == ["timestamp", "channel"]
    assert first.split(",")[1] == "hil"
    assert _frames(out) == _frames(candump)


def test_a_malformed_csv_line_is_named(candump, tmp_path, capsys):
    out = tmp_path / "run.csv"
    assert main(["log", "convert", str(candump), str(out)]) == 0
    lines = out.read_text().splitlines()
    lines[3] = lines[3].replace("0x", "0xZZ")
    out.write_text("\n".join(lines) + "\n")
    assert main(["log", "decode", str(out)]) == 2
    assert f"{out}:4: not a CAN frame" in capsys.readouterr().err


def test_unknown_log_kinds_and_missing_files_are_errors(tmp_path, capsys):
    assert main(["log", "decode", str(tmp_path / "x.trc")]) == 2
    assert "expected a CAN log ending in .log, .asc, .blf, .csv, found '.trc'" in capsys.readouterr().err
    assert main(["log", "decode", str(tmp_path / "x.log")]) == 2
    assert "x.log: no such CAN log" in capsys.readouterr().err


def test_decode_shows_choices_units_and_exact_integers(candump, capsys):
    assert main(["log", "decode", str(candump)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == f"{T0:.6f} hil PlantSync Tick=0 Mode=Lockstep Running=1 Mac=0"
    assert out[1].endswith("hil DG1_Measurement Voltage=48.000 V Current=10.000 A Tick=0 Mac=0")
    status = next(line for line in out if " DG1_Status " in line)
    assert "State=Ready" in status and f"GainChecksum={CHECKSUM}" in status and "GainVersion=7" in status
    assert "e+" not in status


def test_decode_follows_the_uds_conversation(candump, capsys):
    assert main(["log", "decode", str(candump)]) == 0
    uds = capsys.readouterr().out.splitlines()[-4:]
    assert uds[0].endswith(
        "DG1_DiagRequest ISO-TP single frame: UDS request ReadDataByIdentifier (0x22), 3 bytes [22 d0 02]"
    )
    assert uds[1].endswith("DG1_DiagResponse ISO-TP first frame of 11 bytes")
    assert uds[2].endswith("DG1_DiagRequest ISO-TP flow control: continue to send, block size 0, STmin 0 ms")
    assert uds[3].endswith(
        "DG1_DiagResponse ISO-TP consecutive frame 1, complete: UDS positive response to ReadDataByIdentifier,"
        " 11 bytes [62 d0 02 9c 05 ab cd ef 01 02 03]"
    )


def test_decode_names_refused_frames(tmp_path, capsys):
    path = tmp_path / "bad.log"
    wire = Wire()
    with can.Logger(str(path)) as log:
        msg = wire.encode("DG1_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": 1})
        log.on_message_received(
            can.Message(arbitration_id=msg.arbitration_id, data=msg.data[:4], is_extended_id=False)
        )
        log.on_message_received(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
    assert main(["log", "decode", str(path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert "DG1_Measurement refused (wrong length or a value out of range)" in out[0]
    assert "0x7FF not in the DBC" in out[1]


def test_plot_is_on_simulated_time_with_units(candump):
    from dcmg.runtime.log_series import signal_series

    series = signal_series(candump, ["DG1_Measurement.Voltage", "DG1_Measurement.Current"])
    assert series.period_s == PERIOD_S  # from PlantStatus SimTime at its PlantSync tick
    volts = series.signals[0]
    assert volts.unit == "V" and series.signals[1].unit == "A"
    assert volts.time_s.tolist() == [k * PERIOD_S for k in range(50)]  # not the 2.1 ms wall steps
    assert volts.values[-1] == pytest.approx(48.049)


def test_plot_writes_next_to_the_log_and_names_bad_signals(candump, tmp_path, capsys, monkeypatch):
    elsewhere = tmp_path / "cwd"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert main(["log", "plot", str(candump), "--signal", "DG1_Measurement.Voltage"]) == 0
    png = candump.with_suffix(".plot.png")
    assert png.read_bytes()[:4] == b"\x89PNG" and str(png) in capsys.readouterr().out
    assert list(elsewhere.iterdir()) == []
    assert main(["log", "plot", str(candump), "--signal", "DG1_Measurement.Volts"]) == 2
    assert "message DG1_Measurement has no signal 'Volts'" in capsys.readouterr().err


def test_plot_without_plant_sync_says_so(tmp_path, capsys):
    path = tmp_path / "nosync.log"
    with can.Logger(str(path)) as log:
        log.on_message_received(
            Wire().encode("DG1_Measurement", {"Voltage": 48.0, "Current": 1.0, "Tick": 1})
        )
    assert main(["log", "plot", str(path), "--signal", "DG1_Measurement.Voltage"]) == 2
    assert "has no PlantSync frame" in capsys.readouterr().err


def test_the_dbc_path_is_absolute_and_shipped(capsys):
    assert main(["dbc", "path"]) == 0
    path = Path(capsys.readouterr().out.strip())
    assert path.is_absolute() and path.name == "microgrid.dbc" and path.read_text().startswith("VERSION")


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


@pytest.fixture(scope="module")
def compose() -> dict:
    from ruamel.yaml import YAML  # check-jsonschema's YAML reader

    return YAML(typ="safe").load((ROOT / "docker-compose.yml").read_text())


CAN_SERVICES = ("hub", "log-can", "log-hil", "plant", "dg1", "dg2", "dg3", "dg4", "report")


def test_compose_nodes_are_healthy_when_ready_and_the_plant_waits_for_them(compose):
    services = compose["services"]
    for n in range(1, 5):
        node = services[f"dg{n}"]
        assert node["environment"]["NODE_ID"] == str(n)
        # healthy: the state the node's last status frame said, which it keeps in this file
        health = "/out/compose/node$${NODE_ID}.health"
        assert node["healthcheck"]["test"][1] == f"grep -Eqx 'READY|RUNNING' {health}"
        assert f"--health-file {health}" in node["entrypoint"][-1]
        assert node["entrypoint"][-1].startswith(f"rm -f {health};")  # a predecessor's word is gone
        assert node["restart"].startswith("on-failure")
        assert services["plant"]["depends_on"][f"dg{n}"] == {"condition": "service_healthy"}
        assert node["depends_on"]["hub"] == {"condition": "service_healthy", "required": False}
    for bus in ("can", "hil"):
        assert services["plant"]["depends_on"][f"log-{bus}"] == {"condition": "service_healthy"}
        assert f"-f /out/compose/bus-{bus}.log" in services[f"log-{bus}"]["entrypoint"][-1]
        assert services[f"log-{bus}"]["stop_signal"] == "SIGINT"
    assert services["plant"]["restart"] == "no"


def test_compose_reads_the_buses_and_the_secret_from_the_environment(compose):
    services = compose["services"]
    assert compose["secrets"]["installation"] == {"file": "./secrets/installation"}
    for name in CAN_SERVICES:
        service = services[name]
        assert service["secrets"] == ["installation"], name
        command = " ".join(service["entrypoint"])
        assert "$${DCMG_CAN}" in command or "$${DCMG_HIL}" in command, name
        assert (
            name == "hub" or "-i $${DCMG_INTERFACE}" in command or "--interface $${DCMG_INTERFACE}" in command
        )
        if name not in ("hub", "log-can", "log-hil", "report"):  # these read frames or files only
            assert "--secret-file /run/secrets/installation" in command, name
    assert '"$${DCMG_CAN}" "$${DCMG_HIL}"' in services["hub"]["entrypoint"][-1]
    viewer = services["viewer"]
    assert "--serve-web" in viewer["entrypoint"] and "9090:9090" in viewer["ports"]


def test_the_build_context_leaves_out_the_venv_the_output_and_the_secrets():
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert {".venv/", "out/", "secrets/", ".git/"} <= set(ignored)


def test_an_asc_start_with_fewer_than_100_ms_comes_back_exactly(tmp_path):
    """The header's milliseconds are written with three digits (58 ms is ".058", not ".58")."""
    import can

    from dcmg.runtime.log_formats import read_log, write_log

    stamp = 1797452431.058294
    frame = can.Message(
        timestamp=stamp, arbitration_id=0x304, data=b"\x02\x00", is_extended_id=False, channel=0
    )
    write_log([frame], tmp_path / "x.asc")
    (back,) = list(read_log(tmp_path / "x.asc"))
    assert round(back.timestamp, 6) == round(stamp, 6)
