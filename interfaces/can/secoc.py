"""Authenticated CAN frames after AUTOSAR SecOC: a truncated AES-128 CMAC and a freshness value.

A secured frame (``CF_SENSOR_SECURED``, ``CF_ACCEL_CMD_SECURED`` in ``car_following.dbc``,
CAN FD) is the plain frame's bytes (the *authentic PDU*, with its counter and CRC) followed by
the SecOC trailer: the low ``FRESHNESS`` bits of the freshness value and the leading
``AUTHENTICATOR`` bits of the MAC. The layout comes from the DBC; cantools'
``autosar.secoc`` packs and checks it (``apply_authenticator``), and the MAC is the
``cryptography`` package's CMAC with AES-128 over what SecOC authenticates: the Data ID (the
frame id, 16 bits), the authentic PDU and the full freshness value (64 bits).

**Freshness value**: the sender's clock in microseconds (``time.time``), strictly increasing
per sender (AUTOSAR's freshness from a synchronised time base). The receiver rebuilds the
full value from the truncated one as the value nearest its own clock (the truncation wraps
every 71.6 minutes), then requires it to be newer than the last it accepted (no replay, no
reordering) and to say the frame was sent within the age limit, and not in the future (by
more than ``interfaces.can.codec.FUTURE_TOLERANCE_S``). Sender and receiver must share a
clock: one machine, or clocks synchronised to well under a period.

**Key**: 16 random bytes, shared by the two ends, in a key file of 32 hex digits that only its
owner may read or write (``load_key`` refuses group or other permissions, like ssh does for
private keys). ``python -m interfaces.can.secoc FILE`` writes a new one (mode 0600).
"""

from __future__ import annotations

import hmac
import os
import secrets
import stat
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from cantools.autosar.secoc import apply_authenticator
from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics
from cantools.database.can.formats.arxml.secoc_properties import AutosarSecOCProperties
from cryptography.hazmat.primitives.ciphers.algorithms import AES128
from cryptography.hazmat.primitives.cmac import CMAC

KEY_BYTES = 16
"""AES-128."""
FRESHNESS_BITS = 64
"""The full freshness value: microseconds of the sender's clock."""
FRESHNESS_PER_S = 1_000_000
AUTH_ALGORITHM = "AES128-CMAC"
FRESHNESS_ALGORITHM = "sender clock in microseconds, strictly increasing"
MAX_KEY_FILE_BYTES = 1024
SECURED_SUFFIX = "_SECURED"
"""The DBC name of a plain message's secured form (``CF_SENSOR`` -> ``CF_SENSOR_SECURED``)."""
FRESHNESS_SIGNAL = "FRESHNESS"
AUTHENTICATOR_SIGNAL = "AUTHENTICATOR"


class KeyFileError(ValueError):
    """The key file is missing, readable by others or malformed; the message says which."""


def load_key(path: str | Path) -> bytes:
    """The 16-byte key of a key file (32 hex digits) that only its owner can read or write."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as exc:
        raise KeyFileError(f"{p}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{p}: not a regular file")
    if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise KeyFileError(f"{p}: group or others may access it (mode {stat.S_IMODE(st.st_mode):04o}); "
                           f"chmod 600 {p}")
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        raise KeyFileError(f"{p}: owned by another user")
    if st.st_size > MAX_KEY_FILE_BYTES:
        raise KeyFileError(f"{p}: {st.st_size} bytes, not a key file (32 hex digits)")
    text = p.read_text(encoding="ascii", errors="replace").strip()
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != KEY_BYTES:
        raise KeyFileError(f"{p}: expected {2 * KEY_BYTES} hex digits (a {8 * KEY_BYTES}-bit AES key)")
    return key


def secoc_from_key_file(path: str | Path | None) -> SecOC | None:
    """A :class:`SecOC` with the key of ``path`` (None: no authentication); KeyFileError."""
    return None if path is None else SecOC(load_key(path))


def write_new_key(path: str | Path) -> Path:
    """A new random key in a new file (mode 0600; an existing file is never overwritten)."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secrets.token_bytes(KEY_BYTES).hex() + "\n")
    return p


def secoc_specifics(payload_length: int, data_id: int, freshness_tx_bits: int, auth_tx_bits: int
                    ) -> AutosarMessageSpecifics:
    """cantools' SecOC description of one secured message (a DBC cannot say it; cantools'
    ARXML loader fills the same object)."""
    specifics = AutosarMessageSpecifics()
    specifics._secoc = AutosarSecOCProperties(  # noqa: SLF001 (how cantools' own loader sets it)
        auth_algorithm_name=AUTH_ALGORITHM, freshness_algorithm_name=FRESHNESS_ALGORITHM,
        payload_length=payload_length, data_id=data_id, auth_tx_bit_length=auth_tx_bits,
        freshness_bit_length=FRESHNESS_BITS, freshness_tx_bit_length=freshness_tx_bits)
    return specifics


class SecOC:
    """Secures and verifies frames with one key. ``wall_clock`` is the freshness clock."""

    def __init__(self, key: bytes, *, wall_clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"the key must be {KEY_BYTES} bytes")
        self._cipher = AES128(bytes(key))
        self.wall_clock = wall_clock
        self._last_tx: dict[int, int] = {}

    def _authenticator(self, dbmsg: Any, auth_data: bytes | bytearray, freshness_value: int) -> bytes:
        mac = CMAC(self._cipher)
        mac.update(bytes(auth_data))
        return mac.finalize()  # cantools keeps the leading auth_tx_bit_length bits (SecOC's truncation)

    # -- sender ------------------------------------------------------------------------------------
    def next_freshness(self, data_id: int) -> int:
        """This sender's next freshness value for ``data_id``: its clock in us, strictly increasing."""
        fv = max(self._last_tx.get(data_id, -1) + 1, int(self.wall_clock() * FRESHNESS_PER_S))
        self._last_tx[data_id] = fv
        return fv

    def protect(self, dbmsg: Any, data: bytes) -> bytes:
        """``data`` (the whole secured frame, trailer zero) with its freshness and MAC filled in."""
        fv = self.next_freshness(dbmsg.autosar.secoc.data_id)
        return bytes(apply_authenticator(data, dbmsg, self._authenticator, fv))

    # -- receiver ----------------------------------------------------------------------------------
    def full_freshness(self, truncated: int, tx_bits: int, now_s: float) -> int:
        """The full freshness value nearest ``now_s`` with these low ``tx_bits`` bits."""
        now = int(now_s * FRESHNESS_PER_S)
        span = 1 << tx_bits
        delta = (truncated - now + span // 2) % span - span // 2
        return now + delta

    def verify(self, dbmsg: Any, data: bytes, truncated: int, now_s: float) -> int | None:
        """The full freshness value of an authentic frame; None when its MAC is wrong."""
        props = dbmsg.autosar.secoc
        fv = self.full_freshness(truncated, props.freshness_tx_bit_length, now_s)
        expected = apply_authenticator(data, dbmsg, self._authenticator, fv)
        return fv if hmac.compare_digest(bytes(expected), bytes(data)) else None


def main(argv: list[str] | None = None) -> int:
    """``python -m interfaces.can.secoc FILE``: write a new key file (mode 0600)."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0].startswith("-"):
        print("usage: python -m interfaces.can.secoc KEYFILE  (writes a new AES-128 key, mode 0600)", file=sys.stderr)
        return 2
    try:
        print(f"new CAN key: {write_new_key(args[0])}")
    except OSError as exc:
        print(f"{args[0]}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
