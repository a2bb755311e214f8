"""Gain-set signatures: the designer's Ed25519 key signs, nodes and the tester verify.

A checksum only says a file was not damaged; anyone who edits a gain file can recompute
it. A signature says the designer's key produced the file. The designer keeps the private
key (``dcmg secret signing-key PATH`` writes ``PATH``, mode 0600, and ``PATH.pub``); nodes
and ``dcmg deploy`` are given the public key (``--trust PATH.pub``) and then refuse any
gain set that key did not sign.

Keys are stored as PEM (PKCS#8 private key, SubjectPublicKeyInfo public key), so OpenSSL
reads them too. A key is named by its id: the first 16 hex digits of the SHA-256 of its
32 raw public-key bytes.
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path

from cryptography.exceptions import InvalidSignature, UnsupportedAlgorithm
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from dcmg.errors import SigningKeyError

ENV_SIGNING_KEY = "DCMG_SIGNING_KEY"
ENV_TRUST = "DCMG_TRUST"
SIGNATURE_BYTES = 64
PUBLIC_KEY_BYTES = 32
MAX_KEY_FILE_BYTES = 4096


def key_id(public: bytes) -> str:
    """The short name of a raw 32-byte public key (16 hex digits)."""
    return hashlib.sha256(public).hexdigest()[:16]


def new_signing_key(path: str | Path) -> tuple[Path, Path]:
    """Write a fresh private key to ``path`` (0600, never overwritten) and its public key to
    ``path.pub``; returns both paths."""
    target = Path(path)
    pub_path = Path(f"{target}.pub")
    target.parent.mkdir(parents=True, exist_ok=True)
    key = Ed25519PrivateKey.generate()
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    try:
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SigningKeyError(f"signing key {target}: expected a new path, found an existing file") from None
    with os.fdopen(fd, "wb") as handle:
        handle.write(pem)
    pub_path.write_bytes(public_pem(key.public_key()))
    return target, pub_path


def public_pem(public: Ed25519PublicKey) -> bytes:
    """The public key as a PEM SubjectPublicKeyInfo block."""
    return public.public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)


def _read_key_file(path: Path, what: str) -> bytes:
    try:
        size = path.stat().st_size
        if size > MAX_KEY_FILE_BYTES:
            raise SigningKeyError(f"{what} {path}: expected at most {MAX_KEY_FILE_BYTES} B, found {size} B")
        return path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{what} {path}: cannot read it ({exc})") from None


def load_signing_key(path: str | Path) -> Ed25519PrivateKey:
    """The designer's private key in ``path``; refuses a file others may read."""
    source = Path(path)
    data = _read_key_file(source, "signing key")
    mode = source.stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(
            f"signing key {source}: expected mode 0600 (owner only), found {stat.S_IMODE(mode):04o}"
        )
    try:
        key = serialization.load_pem_private_key(data, password=None)
    except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
        raise SigningKeyError(f"signing key {source}: expected a PEM Ed25519 private key ({exc})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningKeyError(f"signing key {source}: expected an Ed25519 key, found {type(key).__name__}")
    return key


def load_trust_key(path: str | Path) -> bytes:
    """The raw 32-byte trusted public key in the PEM file ``path``."""
    source = Path(path)
    data = _read_key_file(source, "trusted key")
    try:
        key = serialization.load_pem_public_key(data)
    except (ValueError, TypeError, UnsupportedAlgorithm) as exc:
        raise SigningKeyError(f"trusted key {source}: expected a PEM Ed25519 public key ({exc})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise SigningKeyError(f"trusted key {source}: expected an Ed25519 key, found {type(key).__name__}")
    return raw_public(key)


def trust_key(path: str | None) -> bytes | None:
    """The key named by ``--trust`` (``path``) or ``DCMG_TRUST``; None if neither."""
    chosen = path if path is not None else os.environ.get(ENV_TRUST)
    return load_trust_key(chosen) if chosen else None


def raw_public(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def sign(key: Ed25519PrivateKey, data: bytes) -> bytes:
    """The 64-byte Ed25519 signature of ``data``."""
    return key.sign(data)


def verify(public: bytes, data: bytes, signature: bytes) -> bool:
    """Whether ``signature`` is the signature of ``data`` by the raw public key ``public``."""
    if len(public) != PUBLIC_KEY_BYTES or len(signature) != SIGNATURE_BYTES:
        return False
    try:
        Ed25519PublicKey.from_public_bytes(public).verify(signature, data)
    except InvalidSignature:
        return False
    return True
