"""The installation secret and the keys derived from it.

One microgrid installation shares one random secret (32 bytes, stored as hex in a file only
its owner can read). Every key the protocol needs is derived from it with HKDF-SHA256, one
key per purpose and node, so a leaked key of one node or one purpose reveals no other:

- ``"uds"``: a node's UDS security-access key (tester ↔ node ``node_id``);
- ``"secoc"``: the MAC key of the frames ``node_id`` sends (0 = the plant).

``dcmg secret new PATH`` writes a secret file; ``--secret-file`` or ``DCMG_SECRET_FILE``
names it for every process of the installation.
"""

from __future__ import annotations

import os
import secrets as _random
import stat
from pathlib import Path

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from dcmg.errors import SecretError

SECRET_BYTES = 32
ENV_SECRET_FILE = "DCMG_SECRET_FILE"
PURPOSES = ("uds", "secoc")


def new_secret_file(path: str | Path) -> Path:
    """Write a fresh random secret to ``path`` with mode 0600; never overwrite one."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SecretError(f"secret file {target}: expected a new path, found an existing file") from None
    with os.fdopen(fd, "w", encoding="ascii") as handle:
        handle.write(_random.token_hex(SECRET_BYTES) + "\n")
    return target


def load_secret_file(path: str | Path) -> bytes:
    """The secret in ``path``; refuses a file that group or others may read or write."""
    source = Path(path)
    try:
        mode = source.stat().st_mode
        text = source.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise SecretError(f"secret file {source}: cannot read it ({exc})") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SecretError(
            f"secret file {source}: expected mode 0600 (owner only), found {stat.S_IMODE(mode):04o}"
        )
    try:
        secret = bytes.fromhex(text)
    except ValueError:
        raise SecretError(f"secret file {source}: expected {2 * SECRET_BYTES} hex digits") from None
    if len(secret) != SECRET_BYTES:
        raise SecretError(f"secret file {source}: expected {SECRET_BYTES} bytes, found {len(secret)}")
    return secret


def installation_secret(path: str | None) -> bytes | None:
    """The secret named by ``--secret-file`` (``path``) or ``DCMG_SECRET_FILE``; None if neither."""
    chosen = path if path is not None else os.environ.get(ENV_SECRET_FILE)
    return load_secret_file(chosen) if chosen else None


def derive_key(secret: bytes, purpose: str, node_id: int, length: int = 16) -> bytes:
    """The ``length``-byte key for ``purpose`` and ``node_id`` (HKDF-SHA256, RFC 5869)."""
    if purpose not in PURPOSES:
        raise ValueError(f"key purpose: expected one of {PURPOSES}, found {purpose!r}")
    info = f"dcmg-hil/{purpose}/{node_id}".encode("ascii")
    return HKDF(algorithm=hashes.SHA256(), length=length, salt=None, info=info).derive(secret)
