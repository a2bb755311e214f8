"""The installation secret file and the keys derived from it."""

from __future__ import annotations

import os

import pytest

from dcmg.cli import main
from dcmg.contract.secrets import (
    SECRET_BYTES,
    derive_key,
    installation_secret,
    load_secret_file,
    new_secret_file,
)
from dcmg.errors import SecretError


def test_a_new_secret_is_owner_only_random_and_never_overwritten(tmp_path):
    a, b = new_secret_file(tmp_path / "a"), new_secret_file(tmp_path / "b")
    assert os.stat(a).st_mode & 0o777 == 0o600
    assert len(load_secret_file(a)) == SECRET_BYTES
    assert load_secret_file(a) != load_secret_file(b)
    with pytest.raises(SecretError, match="existing file"):
        new_secret_file(a)


def test_a_secret_others_can_read_is_refused_with_its_mode(tmp_path):
    path = new_secret_file(tmp_path / "s")
    os.chmod(path, 0o644)
    with pytest.raises(SecretError, match=r"expected mode 0600.*found 0644"):
        load_secret_file(path)


@pytest.mark.parametrize(
    ("text", "message"),
    [("zz", "hex digits"), ("abcd", f"expected {SECRET_BYTES} bytes, found 2"), ("", "found 0")],
)
def test_a_malformed_secret_names_what_was_expected(tmp_path, text, message):
    path = tmp_path / "s"
    path.write_text(text)
    os.chmod(path, 0o600)
    with pytest.raises(SecretError, match=message):
        load_secret_file(path)


def test_keys_differ_by_purpose_and_node_and_follow_the_secret(tmp_path):
    s = load_secret_file(new_secret_file(tmp_path / "s"))
    keys = {derive_key(s, p, n) for p in ("uds", "secoc") for n in range(4)}
    assert len(keys) == 8 and all(len(k) == 16 for k in keys)
    assert derive_key(s, "uds", 1) == derive_key(bytes(s), "uds", 1)
    assert derive_key(bytes(SECRET_BYTES), "uds", 1) != derive_key(s, "uds", 1)
    with pytest.raises(ValueError, match="purpose"):
        derive_key(s, "other", 1)


def test_the_environment_names_the_file_when_no_option_does(tmp_path, monkeypatch):
    path = new_secret_file(tmp_path / "s")
    monkeypatch.delenv("DCMG_SECRET_FILE", raising=False)
    assert installation_secret(None) is None
    monkeypatch.setenv("DCMG_SECRET_FILE", str(path))
    assert installation_secret(None) == load_secret_file(path)


def test_the_secret_command_writes_a_file_and_refuses_to_overwrite(tmp_path, capsys):
    assert main(["secret", "new", str(tmp_path / "s")]) == 0
    assert main(["secret", "new", str(tmp_path / "s")]) == 2
    assert "existing file" in capsys.readouterr().err
