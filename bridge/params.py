"""Named vehicle parameters and the MAVLink parameter protocol (PARAM_REQUEST_LIST / _READ, PARAM_SET,
PARAM_VALUE).

Wire encoding. PARAM_VALUE and PARAM_SET carry every value in a float32 field. REAL32 parameters are the float
itself. INT32 parameters are encoded *bytewise* (the int32's four bytes reinterpreted as a float32), as PX4
does; we announce MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE in AUTOPILOT_VERSION. MAVSDK decodes
bytewise for a PX4 autopilot. pymavlink hands over the raw float (``msg.param_value``): a client recovers an
int with ``struct.unpack('<i', struct.pack('<f', value))[0]`` (see ``decode_wire``).

Bytewise floats of some ints are signalling NaNs, which Python's float conversion may quiet (flip a bit), so
INT32 parameters are limited to |value| <= 2**22, whose encodings are denormals or ordinary floats and survive
any float32 <-> float64 round trip.

Refusals. A PARAM_SET with a NaN/inf value, a value out of [min, max], a non-integer for an INT32, or a value
the parameter's ``guard`` refuses (the vehicle's state forbids the change now, e.g. the estimator while armed)
is not applied: the table answers with PARAM_VALUE carrying the unchanged value (the protocol's only "no") and
a STATUSTEXT naming the reason. A PARAM_SET or PARAM_REQUEST_READ for an unknown id is answered with a
STATUSTEXT only (a PARAM_VALUE for an id that does not exist would create it in a client's cache).
A value the vehicle changes itself (a change it had to undo) is announced with ``ParamService.announce``.
"""
from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass
from enum import IntEnum
from typing import Callable, Iterable

from bridge.codec import MAV

MAX_ID_LEN = 16
INT32_LIMIT = 2 ** 22  # |INT32 parameter| bound, so the bytewise float is never a NaN (see module doc)


class ParamType(IntEnum):
    REAL32 = MAV.MAV_PARAM_TYPE_REAL32
    INT32 = MAV.MAV_PARAM_TYPE_INT32


class ParamError(ValueError):
    """An invalid parameter definition, an unknown id, or a refused value (the message says which)."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: id (<= 16 ASCII chars), type, default, inclusive [min, max], description, unit."""

    name: str
    type: ParamType
    default: float
    min: float
    max: float
    description: str = ""
    unit: str = ""

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > MAX_ID_LEN or not self.name.isascii() or "\0" in self.name:
            raise ParamError(f"parameter id {self.name!r} must be 1..{MAX_ID_LEN} ASCII characters")
        if not all(math.isfinite(v) for v in (self.default, self.min, self.max)):
            raise ParamError(f"{self.name}: default, min and max must be finite")
        if not self.min <= self.default <= self.max:
            raise ParamError(f"{self.name}: default {self.default} outside [{self.min}, {self.max}]")
        if self.type == ParamType.INT32:
            if any(v != int(v) for v in (self.default, self.min, self.max)):
                raise ParamError(f"{self.name}: INT32 default/min/max must be integers")
            if self.min < -INT32_LIMIT or self.max > INT32_LIMIT:
                raise ParamError(f"{self.name}: INT32 range must lie within +-{INT32_LIMIT} (bytewise encoding)")


def encode_wire(ptype: ParamType, value: float) -> float:
    """The float32 field value for a parameter value (bytewise for INT32)."""
    if ptype == ParamType.INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_wire(ptype: ParamType, wire: float) -> float:
    """Inverse of encode_wire: the value a float32 field carries for a parameter of type ptype."""
    if ptype == ParamType.INT32:
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def _id_str(raw) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\0", 1)[0]


class ParamTable:
    """Named parameters with range checks and change callbacks. Values are floats (integral for INT32)."""

    def __init__(self, specs: Iterable[ParamSpec] = ()):
        self._specs: list[ParamSpec] = []
        self._index: dict[str, int] = {}
        self._values: dict[str, float] = {}
        self._callbacks: dict[str, Callable[[str, float], None]] = {}
        self._guards: dict[str, Callable[[str, float], None]] = {}
        for s in specs:
            self.add(s)

    def add(self, spec: ParamSpec, on_change: Callable[[str, float], None] | None = None,
            guard: Callable[[str, float], None] | None = None) -> None:
        """Add a parameter at its default; on_change(name, new_value) runs after every accepted change;
        guard(name, new_value) runs before a change and refuses it by raising ParamError (the value is kept)."""
        if spec.name in self._index:
            raise ParamError(f"parameter {spec.name} defined twice")
        self._index[spec.name] = len(self._specs)
        self._specs.append(spec)
        self._values[spec.name] = float(spec.default)
        if on_change is not None:
            self._callbacks[spec.name] = on_change
        if guard is not None:
            self._guards[spec.name] = guard

    def on_change(self, name: str, callback: Callable[[str, float], None],
                  guard: Callable[[str, float], None] | None = None) -> None:
        """Set the change callback (and guard, if given) of an existing parameter (see add)."""
        self.spec(name)
        self._callbacks[name] = callback
        if guard is not None:
            self._guards[name] = guard

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name: str) -> bool:
        return name in self._index

    @property
    def names(self) -> list[str]:
        return [s.name for s in self._specs]

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[self._index[name]]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def index(self, name: str) -> int:
        self.spec(name)
        return self._index[name]

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._specs):
            raise ParamError(f"parameter index {index} outside [0, {len(self._specs) - 1}]")
        return self._specs[index].name

    def get(self, name: str) -> float:
        self.spec(name)
        return self._values[name]

    def check(self, name: str, value: float) -> float:
        """The value as it would be stored; raises ParamError naming why it would be refused."""
        s = self.spec(name)
        v = float(value)
        if not math.isfinite(v):
            raise ParamError(f"{name}: value {v} is not finite")
        if s.type == ParamType.INT32 and v != int(v):
            raise ParamError(f"{name}: {v} is not an integer")
        if not s.min <= v <= s.max:
            raise ParamError(f"{name}: {v:g} outside [{s.min:g}, {s.max:g}]{' ' + s.unit if s.unit else ''}")
        if s.type == ParamType.REAL32:
            v = struct.unpack("<f", struct.pack("<f", v))[0]  # what the wire can carry
        return v

    def set(self, name: str, value: float, *, callbacks: bool = True) -> float:
        """Set a value (raises ParamError and keeps the old one if refused by the checks or the guard);
        returns the stored value. callbacks False: neither guard nor on_change runs (the vehicle recording a
        value it set itself)."""
        v = self.check(name, value)
        changed = v != self._values[name]
        if changed and callbacks and name in self._guards:
            self._guards[name](name, v)
        self._values[name] = v
        if changed and callbacks and name in self._callbacks:
            self._callbacks[name](name, v)
        return v


class ParamService:
    """The parameter protocol over a ParamTable. ``handle`` consumes a message; ``pending`` yields the
    replies to send, at most ``max_per_step`` PARAM_VALUEs a call, so that a PARAM_REQUEST_LIST is streamed
    over several server steps instead of in one burst."""

    def __init__(self, table: ParamTable, mav, max_per_step: int = 16,
                 notify: Callable[[int, str], None] | None = None):
        """mav: a pymavlink MAVLink object (for *_encode); notify(severity, text) gets the refusal texts."""
        self.table = table
        self.mav = mav
        self.max_per_step = max_per_step
        self.notify = notify or (lambda severity, text: None)
        self._queue: deque[int] = deque()
        self.refused = 0

    def _queue_index(self, i: int) -> None:
        if i not in self._queue:
            self._queue.append(i)

    def handle(self, msg) -> bool:
        """Process a PARAM_* message addressed to us; True if it was a parameter message."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for i in range(len(self.table)):
                self._queue_index(i)
            return True
        if kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                if msg.param_index < len(self.table):
                    self._queue_index(msg.param_index)
                else:
                    self.notify(MAV.MAV_SEVERITY_WARNING, f"param index {msg.param_index} does not exist")
                return True
            name = _id_str(msg.param_id)
            if name in self.table:
                self._queue_index(self.table.index(name))
            else:
                self.notify(MAV.MAV_SEVERITY_WARNING, f"param {name!r} does not exist")
            return True
        if kind == "PARAM_SET":
            name = _id_str(msg.param_id)
            if name not in self.table:
                self.notify(MAV.MAV_SEVERITY_WARNING, f"param set refused: {name!r} does not exist")
                return True
            spec = self.table.spec(name)
            try:
                self.table.set(name, decode_wire(spec.type, msg.param_value))
            except ParamError as e:
                self.refused += 1
                self.notify(MAV.MAV_SEVERITY_WARNING, f"param set refused: {e}")
            except Exception as e:  # an on_change callback failed: report, keep serving
                self.notify(MAV.MAV_SEVERITY_ERROR, f"param {name}: change handler failed: {e}")
            self._queue_index(self.table.index(name))  # the value now held: new, or old if refused
            return True
        return False

    def announce(self, name: str) -> None:
        """Send the parameter's current value (a change the vehicle made itself) at the next pending()."""
        self._queue_index(self.table.index(name))

    def pending(self) -> list:
        """Up to max_per_step PARAM_VALUE messages due now."""
        out = []
        while self._queue and len(out) < self.max_per_step:
            out.append(self.value_message(self._queue.popleft()))
        return out

    def value_message(self, index: int):
        name = self.table.name_at(index)
        spec = self.table.spec(name)
        return self.mav.param_value_encode(name.encode("ascii"), encode_wire(spec.type, self.table.get(name)),
                                           int(spec.type), len(self.table), index)
