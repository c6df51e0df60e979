"""MAVLink 2 message signing for a bridge.codec.MavEndpoint: keys, signing of what we send, checking of what
we receive.

Keys (32 bytes, a secret shared with the ground station):
  * ``load_key_file(path)``: the file holds 64 hex digits (surrounding whitespace allowed) or exactly 32 raw
    bytes; nothing else (no passphrases in files: a 32-character passphrase would be indistinguishable from a
    raw key). The file must not be readable by group or others (like ssh's private keys) unless told.
  * ``key_from_env()``: PHONEPILOT_MAVLINK_KEY holds 64 hex digits.
  * ``key_from_passphrase(text)``: sha256 of the UTF-8 text, the key MAVProxy's ``signing setup <passphrase>``
    makes, so one passphrase gives the same key here and in MAVProxy.
  * ``key_from_file_or_env(path)``: what the command-line tools use: the file if a path is given, else the
    environment variable, else None (unsigned).
Key material never appears in a repr, str, log record or exception message: ``SigningKey`` shows only an
8-hex-digit fingerprint (sha256 of a label and the key: it reveals nothing about the key but tells two ends
whether they hold the same one). Bad key material -> ``SigningError`` naming the source, never the content.

Outgoing (pymavlink's own signer, ``MAVLink.signing``): link id ``link_id``, timestamp in 10 us units since
2015-01-01 00:00 UTC from the wall clock, never going back (it is at least last + 1 per packet, so a wall
clock step back does not repeat timestamps), raised to any newer timestamp received correctly signed (spec).

Incoming: checked here, not by pymavlink. pymavlink's MAVLink.check_signature records a stream's timestamp
*before* it checks the signature, so a single forged packet (any key) carrying a far-future timestamp and a
real ground station's (link id, system, component) makes every later genuine packet of that stream "old":
a lock-out from one unauthenticated datagram. ``MessageSigner.accept`` checks the signature first
(constant-time compare), then the replay rule, and only then updates the stream: per (link id, system,
component) a timestamp must exceed the last one accepted; a stream not seen before is accepted if its
timestamp is at most ``new_stream_window_s`` behind our own (the spec's one minute). Unsigned messages are
rejected except the ids in ``allow_unsigned`` (HEARTBEAT and RADIO_STATUS: discovery and radio feedback, as
the signing spec suggests); a signed message with a bad signature is rejected whatever its id.
Counters: unsigned, bad_signature, replayed (rejections); accepted_signed, accepted_unsigned (``counts()``
gives them as a dict, ``rejection_text()`` as a line for a summary).
"""
from __future__ import annotations

import hashlib
import hmac
import logging
import os
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Mapping

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)

KEY_ENV = "PHONEPILOT_MAVLINK_KEY"
KEY_LEN = 32
EPOCH_2015_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC
TICKS_PER_S = 100_000  # signing timestamps count 10 us
SIG_BLOCK_LEN = 13  # link id (1) + timestamp (6) + signature (6)
DEFAULT_ALLOW_UNSIGNED = frozenset({mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})


class SigningError(ValueError):
    """Bad key material or signing settings; the message names the source, never the key."""


class SigningKey:
    """A 32-byte MAVLink signing key. ``secret`` [bytes]: the key itself (do not log it)."""

    __slots__ = ("_secret", "source")

    def __init__(self, secret: bytes, source: str = "bytes"):
        if not isinstance(secret, (bytes, bytearray)) or len(secret) != KEY_LEN:
            n = len(secret) if isinstance(secret, (bytes, bytearray)) else type(secret).__name__
            raise SigningError(f"signing key from {source}: need {KEY_LEN} bytes, got {n}")
        if not any(secret):
            raise SigningError(f"signing key from {source}: all zero (that key means 'signing off' in MAVLink)")
        self._secret = bytes(secret)
        self.source = source

    @property
    def secret(self) -> bytes:
        return self._secret

    @property
    def fingerprint(self) -> str:
        """8 hex digits identifying the key (not derived reversibly: safe to show)."""
        return hashlib.sha256(b"phonepilot mavlink key id\x00" + self._secret).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint}, source={self.source!r})"

    __str__ = __repr__

    def __eq__(self, other: object) -> bool:
        return isinstance(other, SigningKey) and hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(self.fingerprint)


def key_from_hex(text: str, source: str) -> SigningKey:
    """A key from 64 hex digits (surrounding whitespace ignored); ``source`` names where it came from."""
    s = text.strip()
    if len(s) != 2 * KEY_LEN:
        raise SigningError(f"signing key from {source}: need {2 * KEY_LEN} hex digits, got {len(s)} characters")
    try:
        raw = bytes.fromhex(s)
    except ValueError:
        raise SigningError(f"signing key from {source}: not hexadecimal") from None
    return SigningKey(raw, source)


def key_from_passphrase(text: str) -> SigningKey:
    """sha256(passphrase, UTF-8): the key MAVProxy's ``signing setup <passphrase>`` uses."""
    if not text:
        raise SigningError("signing passphrase: empty")
    return SigningKey(hashlib.sha256(text.encode("utf-8")).digest(), "passphrase")


def load_key_file(path: str | os.PathLike, *, allow_shared: bool = False) -> SigningKey:
    """A key from a file of 64 hex digits or exactly 32 raw bytes. The file must not be accessible by group
    or others unless ``allow_shared``."""
    p = Path(path)
    source = f"file {str(p)!r}"
    try:
        st = p.stat()
        raw = p.read_bytes()
    except OSError as e:
        raise SigningError(f"signing key from {source}: cannot read ({e.strerror or type(e).__name__})") from None
    if not allow_shared and st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningError(f"signing key from {source}: mode {stat.S_IMODE(st.st_mode):o} lets group/others "
                           f"read it (chmod 600, or allow_shared=True)")
    if len(raw) == KEY_LEN:
        return SigningKey(raw, source)
    try:
        text = raw.decode("ascii")
    except UnicodeDecodeError:
        raise SigningError(f"signing key from {source}: {len(raw)} bytes, neither {KEY_LEN} raw bytes "
                           f"nor {2 * KEY_LEN} hex digits") from None
    return key_from_hex(text, source)


def key_from_env(name: str = KEY_ENV, environ: Mapping[str, str] | None = None) -> SigningKey | None:
    """The key in environment variable ``name`` (64 hex digits), or None if it is unset or empty."""
    env = os.environ if environ is None else environ
    text = env.get(name, "")
    if not text.strip():
        return None
    return key_from_hex(text, f"environment variable {name}")


def key_from_file_or_env(path: str | os.PathLike | None, name: str = KEY_ENV,
                         environ: Mapping[str, str] | None = None) -> SigningKey | None:
    """The key in file ``path`` if given (load_key_file), else in environment variable ``name``, else None."""
    if path:
        return load_key_file(path)
    return key_from_env(name, environ)


def unix_to_ticks(t_unix_s: float) -> int:
    """Signing timestamp [10 us since 2015-01-01 UTC] of a Unix time [s] (0 before 2015)."""
    return max(0, int((t_unix_s - EPOCH_2015_UNIX_S) * TICKS_PER_S))


@dataclass(frozen=True)
class SigningOptions:
    """link_id: ours on this link (0..255; unique per link of this system); allow_unsigned: message ids
    accepted unsigned; new_stream_window_s [s]: how far behind our clock a new stream's first timestamp may
    be (spec: 60 s); max_streams: bound on remembered streams (the oldest is forgotten)."""

    link_id: int = 0
    allow_unsigned: frozenset[int] = DEFAULT_ALLOW_UNSIGNED
    new_stream_window_s: float = 60.0
    max_streams: int = 256


class MessageSigner:
    """Signing state of one MAVLink link. ``clock`` [s]: Unix time (time.time).

    ``attach(mav)`` makes pymavlink sign everything packed with ``mav``; ``before_send()`` brings the
    outgoing timestamp up to the clock; ``accept(msg)`` says whether a parsed incoming message may be used."""

    def __init__(self, key: SigningKey, options: SigningOptions = SigningOptions(),
                 clock: Callable[[], float] = time.time):
        if not isinstance(key, SigningKey):
            raise SigningError(f"MessageSigner needs a SigningKey, got {type(key).__name__}")
        if not 0 <= options.link_id <= 255:
            raise SigningError(f"link_id {options.link_id} outside 0..255")
        if not options.new_stream_window_s >= 0.0 or options.max_streams < 1:
            raise SigningError("new_stream_window_s must be >= 0 s and max_streams >= 1")
        self._key = key
        self.options = options
        self.clock = clock
        self._mav: mavlink2.MAVLink | None = None
        self._timestamp = unix_to_ticks(clock())  # our latest timestamp [10 us] when not attached
        self._streams: dict[tuple[int, int, int], int] = {}
        self.unsigned = 0
        self.bad_signature = 0
        self.replayed = 0
        self.accepted_signed = 0
        self.accepted_unsigned = 0

    def __repr__(self) -> str:
        return (f"MessageSigner(key={self._key!r}, link_id={self.options.link_id}, unsigned={self.unsigned}, "
                f"bad_signature={self.bad_signature}, replayed={self.replayed})")

    @property
    def key_fingerprint(self) -> str:
        return self._key.fingerprint

    @property
    def rejected(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed

    def counts(self) -> dict[str, int | str]:
        """The counters, and the key's fingerprint (``key``), for a run's summary."""
        return {"key": self._key.fingerprint, "unsigned": self.unsigned, "bad_signature": self.bad_signature,
                "replayed": self.replayed, "accepted_signed": self.accepted_signed,
                "accepted_unsigned": self.accepted_unsigned}

    def rejection_text(self) -> str:
        """E.g. 'rejected 3 (unsigned 1, bad signature 1, replayed 1)'."""
        return (f"rejected {self.rejected} (unsigned {self.unsigned}, bad signature {self.bad_signature}, "
                f"replayed {self.replayed})")

    @property
    def timestamp(self) -> int:
        """Our current signing timestamp [10 us since 2015-01-01]: the next packet gets at least this."""
        return self._mav.signing.timestamp if self._mav is not None else self._timestamp

    def _raise_timestamp(self, ticks: int) -> None:
        if self._mav is not None:
            self._mav.signing.timestamp = max(self._mav.signing.timestamp, ticks)
        else:
            self._timestamp = max(self._timestamp, ticks)

    def attach(self, mav: mavlink2.MAVLink) -> None:
        """Sign everything packed with ``mav`` from now on (pymavlink's sign_packet does the hashing)."""
        s = mav.signing
        s.secret_key = self._key.secret
        s.link_id = self.options.link_id
        s.sign_outgoing = True
        s.timestamp = max(s.timestamp, self._timestamp)
        self._mav = mav
        log.info("MAVLink signing on: system %d component %d link id %d key %s", mav.srcSystem,
                 mav.srcComponent, self.options.link_id, self._key.fingerprint)

    def before_send(self) -> None:
        """Bring the outgoing timestamp up to the wall clock (pymavlink only adds 1 per packet)."""
        self._raise_timestamp(unix_to_ticks(self.clock()))

    def accept(self, msg: mavlink2.MAVLink_message) -> bool:
        """True if ``msg`` (parsed, CRC good) is correctly signed and fresh, or an allowed unsigned id."""
        buf = bytes(msg.get_msgbuf())
        signed = len(buf) > 2 and buf[0] == mavlink2.PROTOCOL_MARKER_V2 and buf[2] & mavlink2.MAVLINK_IFLAG_SIGNED
        if not signed:
            if msg.get_msgId() in self.options.allow_unsigned:
                self.accepted_unsigned += 1
                return True
            self.unsigned += 1
            log.debug("unsigned %s from %d/%d rejected", msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent())
            return False
        if len(buf) < 12 + SIG_BLOCK_LEN:
            self.bad_signature += 1
            return False
        link_id = buf[-SIG_BLOCK_LEN]
        ticks = int.from_bytes(buf[-12:-6], "little")
        expected = hashlib.sha256(self._key.secret + buf[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, buf[-6:]):
            self.bad_signature += 1
            log.debug("bad signature on %s from %d/%d link %d", msg.get_type(), msg.get_srcSystem(),
                      msg.get_srcComponent(), link_id)
            return False
        stream = (link_id, msg.get_srcSystem(), msg.get_srcComponent())
        last = self._streams.get(stream)
        now = max(self.timestamp, unix_to_ticks(self.clock()))
        if (last is not None and ticks <= last) or (
                last is None and ticks + self.options.new_stream_window_s * TICKS_PER_S < now):
            self.replayed += 1
            log.debug("replayed/stale %s from stream %s", msg.get_type(), stream)
            return False
        self._streams.pop(stream, None)
        self._streams[stream] = ticks  # most recent last, for the bound below
        while len(self._streams) > self.options.max_streams:
            self._streams.pop(next(iter(self._streams)))
        self._raise_timestamp(ticks)
        msg._signed, msg._link_id = True, link_id  # what pymavlink's get_signed()/get_link_id() report
        self.accepted_signed += 1
        return True
