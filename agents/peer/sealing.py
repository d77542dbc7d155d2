"""The keys inside a CONFIG / PLANT_CONFIG reply, sealed for one process (protocol v2, 7.2).

``{"nonce": hex(12 B), "box": hex}`` with ``box = ChaCha20-Poly1305(E_p).encrypt(nonce,
plaintext, aad)``, ``E_p`` the process's seal key (:func:`~bipform.agents.peer.keyring.seal_key`),
``aad = b"bipform/v2/<run>/config/<subject>"`` and the plaintext the compact JSON
``{"keys": {channel: hex}, "out": {"<j>": [i, ...]}}``: the channel keys of the process's
agent (participant) ``subject`` and the receivers of the ETA it signs.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from typing import Any

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import ChaCha20Poly1305

from ...errors import ProtocolError
from .keyring import label, seal_key

__all__ = ["seal_keys", "open_keys"]

NONCE_SIZE = 12


def seal_keys(
    process_secret: bytes,
    run_id: str,
    subject: int,
    keys: Mapping[str, bytes],
    *,
    out: Mapping[int, Iterable[int]] | None = None,
    nonce: bytes | None = None,
) -> dict[str, str]:
    """The sealed box of ``keys`` (and ``out``) for the process holding ``process_secret``."""
    nonce = os.urandom(NONCE_SIZE) if nonce is None else nonce
    if len(nonce) != NONCE_SIZE:
        raise ValueError(f"nonce: expected {NONCE_SIZE} bytes, got {len(nonce)}")
    plain = {
        "keys": {c: k.hex() for c, k in sorted(keys.items())},
        "out": {str(j): sorted(int(i) for i in v) for j, v in sorted((out or {}).items())},
    }
    text = json.dumps(plain, separators=(",", ":"), sort_keys=True).encode("utf-8")
    aead = ChaCha20Poly1305(seal_key(process_secret, run_id))
    box = aead.encrypt(nonce, text, label(run_id, f"config/{subject}"))
    return {"nonce": nonce.hex(), "box": box.hex()}


def open_keys(
    process_secret: bytes, run_id: str, subject: int, sealed: Any, *, who: str
) -> tuple[dict[str, bytes], dict[int, tuple[int, ...]]]:
    """``(keys, out)`` of a sealed box; ProtocolError naming ``who`` when it does not open."""
    try:
        nonce = bytes.fromhex(sealed["nonce"])
        box = bytes.fromhex(sealed["box"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ProtocolError(
            f"{who}: the configuration's sealed keys are malformed ({exc!r})"
        ) from exc
    aead = ChaCha20Poly1305(seal_key(process_secret, run_id))
    try:
        text = aead.decrypt(nonce, box, label(run_id, f"config/{subject}"))
    except (InvalidTag, ValueError) as exc:
        raise ProtocolError(
            f"{who}: the configuration's sealed keys do not open with this process's key"
        ) from exc
    obj = json.loads(text.decode("utf-8"))
    keys = {str(c): bytes.fromhex(h) for c, h in obj["keys"].items()}
    out = {int(j): tuple(int(i) for i in v) for j, v in obj["out"].items()}
    return keys, out
