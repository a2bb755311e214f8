"""The diagnostic contract between node and tester: UDS identifiers, timings, limits and the
security-access key (ISO 14229 services on the DBC's DGn_Diag* IDs).

The key a node expects for a seed is HMAC-SHA256 under that node's UDS key, which is
derived from the installation secret with HKDF (:func:`dcmg.contract.secrets.derive_key`,
purpose ``"uds"``): there is no default secret and no passphrase, and the key of one node
opens no other.
"""

from __future__ import annotations

import hashlib
import hmac

from dcmg.contract.secrets import derive_key

ROUTINE_ACTIVATE = 0xFF00
"""Verify and activate the downloaded gain set (option 00 not running, 01 hot swap)."""
ROUTINE_CONFIRM = 0xFF01
"""Confirm the gain set on probation now (it will not be reverted)."""
DID_VERSION, DID_CHECKSUM, DID_NODE, DID_BANK = 0xD001, 0xD002, 0xD003, 0xD004
"""D004: the gain bank, 0 confirmed, 1 on probation (reverts unless confirmed)."""
MAX_BLOB = 64 * 1024
MAX_BLOCK = 256
SEED_BYTES = 16
KEY_BYTES = 16
S3_SERVER_S = 5.0
"""ISO 14229-2 S3: a non-default session without a request for this long [s] ends (back
to the default session, security relocked)."""
TESTER_PRESENT_S = 2.0
"""The tester sends TesterPresent when it has sent nothing for this long [s] (< S3)."""


def node_key(secret: bytes, node_id: int) -> bytes:
    """Node ``node_id``'s UDS key from the installation secret."""
    return derive_key(secret, "uds", node_id, length=32)


def access_key(key: bytes, seed: bytes) -> bytes:
    """The security-access key for ``seed`` under a node's UDS ``key``."""
    return hmac.new(key, seed, hashlib.sha256).digest()[:KEY_BYTES]
