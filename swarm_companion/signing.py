"""MAVLink 2 message signing: the key file, the check of incoming signatures, pymavlink's hooks.

A signed MAVLink 2 frame (incompat flag 0x01) carries 13 more bytes after its CRC: the
sender's link id (1 byte), a 48-bit timestamp in 10 us units since 2015-01-01 00:00 UTC, and
the first 6 bytes of SHA-256 over the secret key followed by the frame from its magic byte to
the timestamp. A receiver keeps the last timestamp of each stream (link id, system,
component) and refuses a frame whose timestamp is not newer (a replay), and a new stream
whose timestamp is more than a minute behind its own clock. These are the rules of the
MAVLink signing specification (mavlink.io, "Message signing").

pymavlink signs outgoing frames itself (``mav.signing``) and calls ``mav.check_signature`` on
each signed frame it parses. Its own check records the frame's timestamp as the stream's
*before* it compares the signature, so one forged frame with a timestamp far ahead would make
every genuine frame after it look like a replay. `SignatureCheck` does the same checks in the
other order (nothing is recorded from a frame whose signature is wrong) and counts each kind
of refusal; `install` puts it in pymavlink's place.

The key file holds the 32-byte secret as 64 hexadecimal digits (one line), readable by its
owner only: ``swarm-gcs keygen FILE`` writes one.
"""

from __future__ import annotations

import argparse
import enum
import hashlib
import hmac
import os
import secrets
import stat
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from swarm_companion.files import replaced

__all__ = [
    "KEY_BYTES",
    "SignatureCheck",
    "SigningCounters",
    "SigningKeyError",
    "Verdict",
    "enable_outgoing",
    "install",
    "read_key",
    "refresh_timestamp",
    "sign_frame",
    "timestamp_now",
    "write_key",
]

KEY_BYTES = 32
EPOCH_2015_UNIX_S = 1_420_070_400  # 2015-01-01 00:00:00 UTC, the signing timestamps' origin
TICKS_PER_S = 100_000  # the timestamp counts 10 us
NEW_STREAM_WINDOW_TICKS = 60 * TICKS_PER_S  # a new stream may be at most a minute behind
SIGNATURE_BLOCK_BYTES = 13  # link id, timestamp (6), signature (6)
_MAGIC_V2 = 0xFD
_IFLAG_SIGNED = 0x01
_HEADER_V2_BYTES = 10


class SigningKeyError(ValueError):
    """A key file that cannot be used: the message names the file and what is wrong."""


def read_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte secret in ``path`` (64 hex digits, whitespace around them ignored).

    Refused with `SigningKeyError`: a missing or unreadable file, a file that group or others
    may read (as ssh refuses a private key), anything but 64 hex digits.
    """
    p = Path(path)
    try:
        st = p.stat()
    except OSError as e:
        raise SigningKeyError(f"signing key {p}: {e.strerror or e}") from None
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"signing key {p}: not a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(
            f"signing key {p}: mode {stat.S_IMODE(st.st_mode):04o} lets others read it;"
            f" run chmod 600 {p}"
        )
    try:
        text = p.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise SigningKeyError(f"signing key {p}: cannot read it as text ({e})") from None
    if len(text) != 2 * KEY_BYTES:
        raise SigningKeyError(
            f"signing key {p}: expected {2 * KEY_BYTES} hex digits (a 32-byte secret),"
            f" found {len(text)} characters"
        )
    try:
        return bytes.fromhex(text)
    except ValueError:
        bad = next(c for c in text if c not in "0123456789abcdefABCDEF")
        raise SigningKeyError(f"signing key {p}: {bad!r} is not a hex digit") from None


def key_argument(
    parser: argparse.ArgumentParser, path: str | os.PathLike[str] | None
) -> bytes | None:
    """A command's ``--signing-key`` read with `read_key` (None when not given); a key that
    cannot be read ends the command through ``parser.error``, naming the option and why."""
    if path is None:
        return None
    try:
        return read_key(path)
    except SigningKeyError as e:
        parser.error(f"--signing-key: {e}")


def write_key(
    path: str | os.PathLike[str], *, force: bool = False, passphrase: str | None = None
) -> bytes:
    """Write a new secret to ``path`` (mode 0600) and return it: random, or with
    ``passphrase`` its SHA-256 (MAVProxy's ``signing setup PASSPHRASE`` derives its key so).

    The file appears whole or not at all (written beside it, then renamed); a missing
    directory is made (mode 0700). An existing file is kept, and `SigningKeyError` raised,
    unless ``force``.
    """
    p = Path(path)
    if p.exists() and not force:
        raise SigningKeyError(f"signing key {p}: the file exists; give --force to replace it")
    try:
        p.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as e:
        raise SigningKeyError(f"signing key {p}: cannot make {p.parent}: {e.strerror}") from None
    if passphrase is None:
        key = secrets.token_bytes(KEY_BYTES)
    else:
        key = hashlib.sha256(passphrase.encode("utf-8")).digest()
    with replaced(p, "w", file_mode=0o600) as f:
        f.write(key.hex() + "\n")
    return key


def timestamp_now(clock: Callable[[], float] = time.time) -> int:
    """The signing timestamp of ``clock()`` (Unix seconds): 10 us units since 2015."""
    return max(int((clock() - EPOCH_2015_UNIX_S) * TICKS_PER_S), 0)


def refresh_timestamp(mav: Any, clock: Callable[[], float] = time.time) -> None:
    """Bring a pymavlink sender's next timestamp up to the clock (never back): each frame
    then carries the time it was sent, or one tick past the previous frame if that is later."""
    signing = mav.signing
    now = timestamp_now(clock)
    if now > signing.timestamp:
        signing.timestamp = now


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """Append the signature block to an unsigned MAVLink 2 frame whose incompat flags already
    say signed (its CRC covers that flag)."""
    body = frame + bytes((link_id,)) + timestamp.to_bytes(6, "little")
    return body + hashlib.sha256(key + body).digest()[:6]


class Verdict(enum.Enum):
    GOOD = "good"  # signed with our key, newer than its stream's last frame
    UNSIGNED = "unsigned"
    BAD_SIGNATURE = "bad signature"  # another key, or bytes changed on the way
    REPLAYED = "replayed"  # a valid signature, but not newer than its stream's last frame
    STALE = "stale"  # a valid signature on a new stream more than a minute behind our clock


@dataclass
class SigningCounters:
    good: int = 0
    unsigned_accepted: int = 0
    unsigned_refused: int = 0
    bad_signature: int = 0
    replayed: int = 0
    stale: int = 0

    @property
    def refused(self) -> int:
        return self.unsigned_refused + self.bad_signature + self.replayed + self.stale


class SignatureCheck:
    """The receiver's side of signing for one key: `verify` a frame, count the outcome.

    ``clock`` gives Unix seconds (the new-stream window is measured against it). Not
    thread-safe: one parser's thread calls it.
    """

    def __init__(self, key: bytes, clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
        self._key = bytes(key)
        self._clock = clock
        self._streams: dict[tuple[int, int, int], int] = {}
        self._highest = 0  # the newest timestamp accepted
        self._failed = False  # the last frame pymavlink asked about failed (see install)
        self.counters = SigningCounters()

    @property
    def key(self) -> bytes:
        return self._key

    def verify(self, frame: bytes | bytearray | memoryview) -> Verdict:
        """The verdict on one whole MAVLink frame (from its magic byte), counted.

        UNSIGNED is counted by the caller, which alone knows whether it accepts the frame
        (`count_unsigned`)."""
        if (
            len(frame) < _HEADER_V2_BYTES + 2 + SIGNATURE_BLOCK_BYTES
            or frame[0] != _MAGIC_V2
            or not frame[2] & _IFLAG_SIGNED
        ):
            return Verdict.UNSIGNED
        c = self.counters
        expected = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(frame[-6:])):
            c.bad_signature += 1
            return Verdict.BAD_SIGNATURE
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (frame[-13], frame[5], frame[6])  # link id, system, component
        last = self._streams.get(stream)
        if last is not None:
            if stamp <= last:
                c.replayed += 1
                return Verdict.REPLAYED
        elif stamp + NEW_STREAM_WINDOW_TICKS < max(self._highest, timestamp_now(self._clock)):
            c.stale += 1
            return Verdict.STALE
        self._streams[stream] = stamp
        if stamp > self._highest:
            self._highest = stamp
        c.good += 1
        return Verdict.GOOD

    def count_unsigned(self, accepted: bool) -> None:
        if accepted:
            self.counters.unsigned_accepted += 1
        else:
            self.counters.unsigned_refused += 1

    # --- pymavlink's hooks ------------------------------------------------------------------
    def _pymavlink_check(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        ok = self.verify(msgbuf) is Verdict.GOOD
        self._failed = not ok
        return ok

    def _pymavlink_unsigned(
        self, accept: Callable[[int], bool] | None
    ) -> Callable[[Any, int], bool]:
        def allow(mav: Any, msg_id: int) -> bool:
            # pymavlink asks this for unsigned frames, and again for signed ones whose check
            # just failed: those are refused (and were counted by verify)
            if self._failed:
                self._failed = False
                return False
            if accept is None:
                return True  # the caller decides, and counts, per message
            accepted = bool(accept(msg_id))
            self.count_unsigned(accepted)
            return accepted

        return allow


def enable_outgoing(
    mav: Any, key: bytes, *, link_id: int = 0, clock: Callable[[], float] = time.time
) -> None:
    """Make a pymavlink ``MAVLink`` object sign what it packs, from ``link_id``, with
    timestamps from ``clock`` onward (`refresh_timestamp` keeps them up with it)."""
    if len(key) != KEY_BYTES:
        raise ValueError(f"a signing key is {KEY_BYTES} bytes, got {len(key)}")
    if not 0 <= link_id <= 255:
        raise ValueError(f"signing link id {link_id} outside 0..255")
    s = mav.signing
    s.secret_key = bytes(key)
    s.link_id = link_id
    s.sign_outgoing = True
    s.timestamp = max(int(s.timestamp), timestamp_now(clock))


def install(
    mav: Any,
    key: bytes,
    *,
    accept_unsigned: Callable[[int], bool] | None,
    link_id: int = 0,
    sign_outgoing: bool = True,
    clock: Callable[[], float] = time.time,
) -> SignatureCheck:
    """Turn signing on in a pymavlink ``MAVLink`` object (``conn.mav``) with our check.

    Outgoing frames are signed by pymavlink (when ``sign_outgoing``, see `enable_outgoing`).
    Every signed frame parsed is checked by the returned `SignatureCheck`; one that fails is
    refused (pymavlink hands back BAD_DATA, reason "Invalid signature"). An unsigned frame is
    passed on when ``accept_unsigned(msg_id)`` is true, else refused the same way; with
    ``accept_unsigned`` None every unsigned frame is passed on, uncounted: the caller decides
    per message (``m._signed``) and counts with `SignatureCheck.count_unsigned`.
    """
    check = SignatureCheck(key, clock)
    if sign_outgoing:
        enable_outgoing(mav, key, link_id=link_id, clock=clock)
    s = mav.signing
    s.secret_key = check.key  # pymavlink checks incoming frames only when a key is set
    s.allow_unsigned_callback = check._pymavlink_unsigned(accept_unsigned)
    mav.check_signature = check._pymavlink_check  # in place of pymavlink's own (see above)
    return check
