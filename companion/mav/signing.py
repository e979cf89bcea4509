"""MAVLink 2 signing: keys, the per-process signing policy, its options.

Timestamps count 10 µs since 2015-01-01 00:00 UTC; keys are 32 bytes,
raw or derived from a passphrase the way MAVProxy derives them
(docs/security.md).
"""

from __future__ import annotations

import hashlib
import os
import stat
import time
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2


class KeyFileError(ValueError):
    """A signing key file that cannot be used; the message says why."""


# MAVLink 2 signing: timestamps count 10 µs since 2015-01-01 00:00 UTC, and
# a stream never seen before is accepted only if at most a minute behind.
SIGNING_EPOCH_S = 1420070400
SIGNING_NEW_STREAM_S = 60.0

# Unsigned requests that only read (``allow_unsigned_readonly``): enough for
# MAVProxy or QGroundControl without the key to connect and watch. Nothing
# here arms, changes mode, commands actuators, assigns roles or subscribes.
READONLY_MSGIDS = frozenset(
    {
        mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
        mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
        mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ,
        mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME,
        mavlink2.MAVLINK_MSG_ID_TIMESYNC,
        mavlink2.MAVLINK_MSG_ID_REQUEST_DATA_STREAM,
        # Reading the mission, fence and rally lists (a ground station does on connect).
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST,
    }
)
READONLY_COMMANDS = frozenset({mavlink2.MAV_CMD_REQUEST_MESSAGE, mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES})
# MAVLink FTP opcodes that only read (list, open read-only, read, CRC, end a
# session): a ground station fetches its parameters this way first, and an
# answer (a NAK where FTP is not served) spares it a time-out.
READONLY_FTP_OPCODES = frozenset({0, 1, 3, 4, 5, 14, 15})


def signing_timestamp(now: float | None = None) -> int:
    """The MAVLink 2 signing timestamp of a Unix time (10 µs units)."""
    return int(((time.time() if now is None else now) - SIGNING_EPOCH_S) * 1e5)


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing setup``/``signing key`` derive."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def load_signing_key(path: str | os.PathLike) -> bytes:
    """A 32-byte key from a file: 32 raw bytes (``heliform-gcs keygen``), 64
    hex digits, or a passphrase line hashed with SHA-256 as MAVProxy does.
    Refuses a file others can read, as ssh does; raises KeyFileError."""
    where = str(path)
    try:
        st = os.stat(path)
        data = _read_small(path)
    except OSError as exc:
        raise KeyFileError(f"{where}: cannot read the signing key: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{where}: the signing key must be a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"{where}: permissions {stat.S_IMODE(st.st_mode):04o} let others read the signing key; "
            f"run chmod 600 {where}"
        )
    if len(data) == 32:
        return bytes(data)
    try:
        text = data.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise KeyFileError(f"{where}: {len(data)} bytes: not a 32-byte key, hex digits or a passphrase") from None
    if not text:
        raise KeyFileError(f"{where}: the signing key file is empty")
    if len(text) == 64 and all(c in "0123456789abcdefABCDEF" for c in text):
        return bytes.fromhex(text)
    return key_from_passphrase(text)


def _read_small(path: str | os.PathLike) -> bytes:
    with open(path, "rb") as f:
        return f.read(4097)


def write_signing_key(path: str | os.PathLike, key: bytes, force: bool = False) -> None:
    """Write a 32-byte key readable by its owner only; raises KeyFileError."""
    if len(key) != 32:
        raise KeyFileError(f"{path}: a signing key is 32 bytes, got {len(key)}")
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise KeyFileError(f"{path}: exists; keep it, or overwrite it with --force") from None
    except OSError as exc:
        raise KeyFileError(f"{path}: cannot write the signing key: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key)
    finally:
        os.close(fd)


def key_fingerprint(key: bytes) -> str:
    """A short name for a key, safe to print: compare it across boards."""
    return hashlib.sha256(b"heliform-key-id" + key).hexdigest()[:16]


@dataclass(frozen=True)
class Signing:
    """MAVLink 2 signing of one process: the key and what unsigned frames
    may still come in (read-only requests, by an explicit option)."""

    key: bytes
    allow_unsigned_readonly: bool = False
    link_id: int = field(default_factory=lambda: os.urandom(1)[0])

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise KeyFileError(f"a signing key is 32 bytes, got {len(self.key)}")


def is_readonly(m: Any) -> bool:
    """Whether an unsigned message only asks to read (READONLY_MSGIDS)."""
    msgid = m.get_msgId()
    if msgid in READONLY_MSGIDS:
        return True
    if msgid in (mavlink2.MAVLINK_MSG_ID_COMMAND_LONG, mavlink2.MAVLINK_MSG_ID_COMMAND_INT):
        return m.command in READONLY_COMMANDS
    if msgid == mavlink2.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL:
        return len(m.payload) > 3 and m.payload[3] in READONLY_FTP_OPCODES
    return False


def add_signing_arguments(ap: Any) -> None:
    """``--signing-key`` and ``--allow-unsigned-readonly`` on an argparse
    parser; every heliform command that talks MAVLink takes the same two."""
    ap.add_argument(
        "--signing-key",
        metavar="FILE",
        help="sign every message with this MAVLink 2 key and accept only signed ones (heliform-gcs keygen)",
    )
    ap.add_argument(
        "--allow-unsigned-readonly",
        action="store_true",
        help="with --signing-key: still answer unsigned read-only requests (a MAVProxy or QGC without the key)",
    )


def signing_from_args(args: Any) -> Signing | None:
    """The Signing the two options above ask for; raises KeyFileError."""
    if args.signing_key is None:
        if args.allow_unsigned_readonly:
            raise KeyFileError("--allow-unsigned-readonly needs --signing-key")
        return None
    return Signing(load_signing_key(args.signing_key), allow_unsigned_readonly=args.allow_unsigned_readonly)
