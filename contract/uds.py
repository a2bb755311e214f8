"""The diagnostic contract between node and tester: UDS identifiers, limits and the
security-access key derivation (ISO 14229 services on the DBC's DGn_Diag* IDs)."""

from __future__ import annotations

import hashlib
import hmac
import os

ROUTINE_ACTIVATE = 0xFF00
DID_VERSION, DID_CHECKSUM, DID_NODE = 0xD001, 0xD002, 0xD003
MAX_BLOB = 64 * 1024
MAX_BLOCK = 256


def derive_key(secret: bytes, seed: bytes) -> bytes:
    """The security-access key for a seed: HMAC-SHA256 with the per-grid secret, 8 bytes."""
    return hmac.new(secret, seed, hashlib.sha256).digest()[:8]


DEFAULT_SECRET = "dcmg-development-secret"


def deployment_secret(text: str | None = None) -> bytes:
    """The secret shared by the nodes and the tester of one grid installation, from the
    operator's passphrase (``--uds-secret`` or ``DCMG_UDS_SECRET``; a development default
    otherwise)."""
    phrase = text if text is not None else os.environ.get("DCMG_UDS_SECRET", DEFAULT_SECRET)
    return hashlib.sha256(b"dcmg-uds|" + phrase.encode("utf-8")).digest()
