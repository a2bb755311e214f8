"""Signed gain files and the parser's bad-input cases: unsigned, forged, re-checksummed,
NaN, infinite, implausible, too deep, too large — each a GainFileError with its reason."""

from __future__ import annotations

import hashlib
import json
import math
import os

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import given, settings
from hypothesis import strategies as st

from dcmg.cli import main
from dcmg.contract.gainfile import MAX_BYTES, decode, encode
from dcmg.contract.plausibility import problems
from dcmg.contract.signing import (
    key_id,
    load_signing_key,
    load_trust_key,
    new_signing_key,
    raw_public,
    trust_key,
)
from dcmg.errors import GainFileError, SigningKeyError
from tests.firmware_sim.conftest import make_gains

KEY = Ed25519PrivateKey.generate()
TRUST = raw_public(KEY.public_key())


def rechecksummed(raw: dict) -> bytes:
    """``raw`` with its sha256 recomputed, as an attacker who edited the file would."""
    body = {k: v for k, v in raw.items() if k not in ("sha256", "signer", "ed25519")}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    extra = {k: raw[k] for k in ("signer", "ed25519") if k in raw}
    return json.dumps({**body, "sha256": hashlib.sha256(canonical.encode()).hexdigest(), **extra}).encode()


def test_a_signed_file_round_trips_and_verifies():
    gains = make_gains()
    data = encode(gains, KEY)
    raw = json.loads(data)
    assert raw["signer"] == key_id(TRUST) and len(bytes.fromhex(raw["ed25519"])) == 64
    assert decode(data, trust=TRUST) == gains
    assert decode(data) == gains  # without a trusted key the checksum alone is checked
    assert encode(decode(data), KEY) == data  # Ed25519 signatures are deterministic


def test_an_unsigned_file_is_refused_when_a_key_is_trusted():
    with pytest.raises(GainFileError, match=f"unsigned, expected a signature by key {key_id(TRUST)}") as info:
        decode(encode(make_gains()), trust=TRUST)
    assert info.value.reason == "signature"


def test_an_edited_file_with_its_checksum_recomputed_is_refused():
    raw = json.loads(encode(make_gains(), KEY))
    raw["controller"]["k_V"] = -5.0
    data = rechecksummed(raw)
    assert decode(data).controller.k_V == -5.0  # the checksum alone cannot tell
    with pytest.raises(GainFileError, match="does not verify") as info:
        decode(data, trust=TRUST)
    assert info.value.reason == "signature"


def test_a_file_signed_by_another_key_is_refused():
    other = Ed25519PrivateKey.generate()
    with pytest.raises(GainFileError, match=f"signed by key .*, expected key {key_id(TRUST)}"):
        decode(encode(make_gains(), other), trust=TRUST)


@pytest.mark.parametrize("signature", ["", "zz", "00" * 64, 12, None])
def test_a_malformed_signature_is_refused(signature):
    raw = json.loads(encode(make_gains(), KEY))
    raw["ed25519"] = signature
    with pytest.raises(GainFileError) as info:
        decode(json.dumps(raw).encode(), trust=TRUST)
    assert info.value.reason == "signature"


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_nan_and_infinite_gains_are_refused(literal):
    data = encode(make_gains()).replace(b'"k_V":-0.5', f'"k_V":{literal}'.encode())
    with pytest.raises(GainFileError, match=f"expected finite numbers, found {literal}") as info:
        decode(data)
    assert info.value.reason == "format"


def test_a_huge_number_is_refused_as_not_finite():
    raw = json.loads(encode(make_gains()))
    raw["controller"]["k_V"] = 1e400  # json writes inf for it
    with pytest.raises(GainFileError) as info:
        decode(rechecksummed(raw))
    assert info.value.reason == "format"


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("controller", "k_V"), 5.0, r"controller.k_V: expected -100 ≤ k_V < 1 \(1 − k_V > 0\), found 5"),
        (("controller", "k_I_per_s"), 80.0, r"controller.k_I_per_s: expected -100000 …"),
        (("controller", "k_C_ohm"), -1e6, r"controller.k_C_ohm: expected -1000 … 0"),
        (("limits", "vsc_max_V"), 600.0, r"limits.vsc_max_V: expected 1e-09 … 65, found 600"),
        (("operating_point", "V_ref_V"), 60.0, r"operating_point.V_ref_V: expected 45.6 … 50.4"),
        (("timing", "control_period_s"), 1e-9, r"timing.control_period_s: expected 1e-05 … 10"),
        (("timeouts", "stale_link_s"), 1e-4, r"timeouts.stale_link_s: expected 0.01 … 60"),
        (("certificate", "command_region_V"), 2e6, r"certificate.command_region_V: expected"),
        (("certificate", "gamma"), 1e30, r"certificate.gamma: expected"),
    ],
)
def test_implausible_gains_are_refused_naming_the_field(path, value, message):
    raw = json.loads(encode(make_gains()))
    raw[path[0]][path[1]] = value
    with pytest.raises(GainFileError, match=message) as info:
        decode(rechecksummed(raw))
    assert info.value.reason == "plausibility"


@pytest.mark.parametrize("k_V", [-3.0, 0.0, 0.96, 1.0, 1.5])
def test_k_V_is_bounded_by_the_passivity_limit_not_by_its_sign(k_V):
    # 1 − k_V > 0 is necessary for a stable loop; the designer writes 0 < k_V < 1 for stiff grids
    raw = json.loads(encode(make_gains()))
    raw["controller"]["k_V"] = k_V
    if k_V < 1.0:
        assert decode(rechecksummed(raw)).controller.k_V == k_V
        return
    with pytest.raises(GainFileError, match=r"controller\.k_V: expected -100 ≤ k_V < 1") as info:
        decode(rechecksummed(raw))
    assert info.value.reason == "plausibility"


def test_gain_bounds_grow_with_the_loop_bandwidth_a_shorter_period_allows():
    # the designer's gains at T_s = 0.05 ms on the built-in grid (k_V ∝ T_s⁻², k_I ∝ T_s⁻³)
    raw = json.loads(encode(make_gains()))
    raw["timing"]["control_period_s"] = 5e-5
    raw["controller"] |= {"k_V": -852.67, "k_C_ohm": -86.065, "k_I_per_s": -661042.5}
    assert decode(rechecksummed(raw)).controller.k_I_per_s == -661042.5
    raw["controller"]["k_I_per_s"] = -661042.5 * 1e4  # off by four orders of magnitude
    with pytest.raises(GainFileError, match=r"controller\.k_I_per_s: expected -8e\+08 … ") as info:
        decode(rechecksummed(raw))
    assert info.value.reason == "plausibility"
    raw["timing"]["control_period_s"] = 1e-3  # the same gains at 1 ms are refused
    raw["controller"]["k_I_per_s"] = -661042.5
    with pytest.raises(GainFileError, match=r"controller\.k_V: expected -100 ≤ k_V < 1"):
        decode(rechecksummed(raw))


def test_a_self_link_is_implausible():
    assert problems(make_gains(node_id=2, neighbours=((2, 0.5),))) == [
        "in_neighbours: expected other nodes only, found node 2 itself"
    ]


def test_deep_nesting_is_refused_without_a_traceback():
    deep = b'{"schema":"dcmg-gains/2","x":' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    with pytest.raises(GainFileError, match="expected at most") as info:
        decode(deep)  # over the size limit already
    assert info.value.reason == "format"
    nested = b'{"a":' + b"[" * 900 + b"]" * 900 + b"}"
    with pytest.raises(GainFileError, match="nesting depth"):
        decode(nested)
    shallow_but_too_deep = b'{"a":[[[[[[[1]]]]]]]}'
    with pytest.raises(GainFileError, match=r"expected nesting depth ≤ 6, found deeper"):
        decode(shallow_but_too_deep)


def test_a_file_over_the_size_limit_is_refused():
    data = encode(make_gains())
    huge = data[:-2] + b',"pad":"' + b"x" * MAX_BYTES + b'"}'
    with pytest.raises(GainFileError, match=f"expected at most {MAX_BYTES} B, found {len(huge)} B"):
        decode(huge)


def test_signing_key_files(tmp_path):
    private, public = new_signing_key(tmp_path / "designer.key")
    assert oct(private.stat().st_mode & 0o777) == "0o600"
    key = load_signing_key(private)
    assert load_trust_key(public) == raw_public(key.public_key())
    with pytest.raises(SigningKeyError, match="expected a new path, found an existing file"):
        new_signing_key(private)
    os.chmod(private, 0o644)
    with pytest.raises(SigningKeyError, match=r"expected mode 0600 .*, found 0644"):
        load_signing_key(private)
    bad = tmp_path / "bad.pub"
    bad.write_text("not a key")
    with pytest.raises(SigningKeyError, match="expected a PEM Ed25519 public key"):
        load_trust_key(bad)
    with pytest.raises(SigningKeyError, match="cannot read it"):
        trust_key(str(tmp_path / "missing.pub"))


# --- any input at all ----------------------------------------------------------------------------

ANY_JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=40,
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=4096))
def test_any_bytes_are_a_gain_set_or_a_gain_file_error(data):
    try:
        decode(data, trust=TRUST)
    except GainFileError as exc:
        assert exc.reason in {"format", "schema", "checksum", "signature", "plausibility"}


@settings(max_examples=300, deadline=None)
@given(ANY_JSON, st.integers(0, 50))
def test_any_json_document_nested_anyhow_is_refused_cleanly(doc, depth):
    for _ in range(depth):
        doc = [doc]
    with pytest.raises(GainFileError):
        decode(json.dumps({"schema": "dcmg-gains/2", "sha256": "0" * 64, "x": doc}).encode())


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\xff\xfe\x00",
        b"[" * 5000,
        b'{"schema":"dcmg-gains/2","k":' + b"[" * 5000 + b"]" * 5000 + b"}",
        b'{"schema":"dcmg-gains/2","k":NaN}',
        b"1e999",
        b'"\\ud800"',
    ],
)
def test_deploy_refuses_hostile_files_with_an_error_and_status_2(tmp_path, capsys, data):
    bad = tmp_path / "node1.json"
    bad.write_bytes(data)
    assert main(["deploy", str(bad), "--interface", "virtual"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: deploy: {bad}: gain file") and "Traceback" not in err


def test_gain_bounds_of_a_hostile_period_are_finite():
    # hypothesis found it: a 1e-263 s period overflowed (1 ms / T_s)³ inside the check
    from dcmg.contract.plausibility import PERIOD_RANGE_S, gain_bounds

    assert gain_bounds(1e-263) == gain_bounds(PERIOD_RANGE_S[0])
    assert gain_bounds(1e300) == gain_bounds(PERIOD_RANGE_S[1]) == gain_bounds(1e-3)
    assert all(map(math.isfinite, gain_bounds(float("nan"))))
