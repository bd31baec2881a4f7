"""The SITL's MAVLink parameter store (PARAM_REQUEST_LIST / READ / SET -> PARAM_VALUE).

The parameter set is data (sitl/parameters.toml). Integers travel bytewise in the float field, as
PX4 (and MAVSDK/QGC talking to PX4) do. Values are checked against their range; a rejected SET is
answered with the unchanged value, as PX4 does, plus a reason the caller can show.
"""
from __future__ import annotations

import math
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PARAMETERS_FILE = Path(__file__).parent / "parameters.toml"

MAV_PARAM_TYPE_INT32 = 6
MAV_PARAM_TYPE_REAL32 = 9


class ParameterError(ValueError):
    """Unknown name, wrong type or out-of-range value."""


@dataclass
class Parameter:
    name: str
    kind: str            # "float" | "int"
    value: float | int
    minimum: float
    maximum: float
    description: str
    index: int

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE_INT32 if self.kind == "int" else MAV_PARAM_TYPE_REAL32

    def wire_value(self) -> float:
        """The float that goes into PARAM_VALUE.param_value."""
        if self.kind == "int":
            return struct.unpack("<f", struct.pack("<i", int(self.value)))[0]
        return float(self.value)


def _int_from_wire(value: float, lo: float, hi: float) -> int | None:
    """Decode an INT32 from the float field: bytewise (PX4, QGC, MAVSDK); or, when the bytewise
    reading is out of range but the float is a whole number in range, a C cast (MAVProxy, older
    pymavlink scripts). Returns None when neither reading is valid."""
    try:
        bytewise = struct.unpack("<i", struct.pack("<f", value))[0]
    except (OverflowError, struct.error):
        bytewise = None
    if bytewise is not None and lo <= bytewise <= hi:
        return bytewise
    if math.isfinite(value) and float(value).is_integer() and lo <= value <= hi:
        return int(value)
    return None


class ParameterStore:
    def __init__(self, path: Path = PARAMETERS_FILE):
        data = tomllib.loads(Path(path).read_text())
        self._params: dict[str, Parameter] = {}
        for i, (name, spec) in enumerate(data.items()):
            if len(name) > 16:
                raise ParameterError(f"{path}: parameter name {name!r} longer than MAVLink's 16 characters")
            kind = spec["type"]
            if kind not in ("float", "int"):
                raise ParameterError(f"{path}: {name}.type must be 'float' or 'int', not {kind!r}")
            cast = int if kind == "int" else float
            self._params[name] = Parameter(name, kind, cast(spec["default"]), float(spec["min"]),
                                           float(spec["max"]), spec.get("description", ""), i)
        self._by_index = list(self._params.values())
        self.on_change: Callable[[str, float | int], None] | None = None

    def __len__(self) -> int:
        return len(self._by_index)

    def __getitem__(self, name: str) -> float | int:
        return self._params[name].value

    def get(self, name: str) -> Parameter:
        try:
            return self._params[name]
        except KeyError:
            raise ParameterError(f"no parameter {name!r}") from None

    def by_index(self, index: int) -> Parameter:
        if not 0 <= index < len(self._by_index):
            raise ParameterError(f"parameter index {index} out of 0..{len(self._by_index) - 1}")
        return self._by_index[index]

    def all(self) -> list[Parameter]:
        return list(self._by_index)

    def set(self, name: str, value: float | int) -> Parameter:
        """Set from a Python number (settings files, the CLI); range-checked."""
        p = self.get(name)
        if not math.isfinite(float(value)) or not p.minimum <= float(value) <= p.maximum:
            raise ParameterError(f"{float(value):g} outside {p.minimum:g}..{p.maximum:g}")
        p.value = int(value) if p.kind == "int" else float(value)
        if self.on_change is not None:
            self.on_change(name, p.value)
        return p

    def set_from_wire(self, name: str, wire_value: float, wire_type: int) -> Parameter:
        """Set from a PARAM_SET; raises ParameterError with the reason when it is refused."""
        p = self.get(name)
        if p.kind == "int":
            v = _int_from_wire(wire_value, p.minimum, p.maximum)
            if v is None:
                raise ParameterError(f"not an integer in {p.minimum:g}..{p.maximum:g}")
            return self.set(name, v)
        return self.set(name, wire_value)


def _name(raw) -> str:
    if isinstance(raw, (bytes, bytearray)):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]


class ParameterProtocol:
    """PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE, over a ParameterStore.

    `handle(msg, link, broadcast, notify)` returns True if it consumed the message. Answers go back
    on the link they came from; a changed value is announced on every link (broadcast), as PX4
    does, and a refused one is explained through notify(text)."""

    TYPES = ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET")

    def __init__(self, store: ParameterStore, sysid: int = 1, compid: int = 1):
        self.store = store
        self.sysid, self.compid = sysid, compid

    def _for_me(self, msg) -> bool:
        return msg.target_system in (self.sysid, 0) and msg.target_component in (self.compid, 0)

    def value_message(self, mav, p: Parameter):
        return mav.param_value_encode(p.name.encode("ascii"), p.wire_value(), p.mav_type, len(self.store), p.index)

    def handle(self, msg, link, broadcast, notify) -> bool:
        kind = msg.get_type()
        if kind not in self.TYPES:
            return False
        if not self._for_me(msg):
            return True
        if kind == "PARAM_REQUEST_LIST":
            for p in self.store.all():
                link.send(self.value_message(link.mav, p))
        elif kind == "PARAM_REQUEST_READ":
            try:
                idx = int(msg.param_index)
                p = self.store.by_index(idx) if idx >= 0 else self.store.get(_name(msg.param_id))
            except ParameterError:
                return True   # unknown: no answer, as PX4 (the client times out and says so)
            link.send(self.value_message(link.mav, p))
        else:
            name = _name(msg.param_id)
            try:
                p = self.store.get(name)
            except ParameterError:
                notify(f"Param set: no parameter {name}"[:50])
                return True
            try:
                self.store.set_from_wire(name, float(msg.param_value), int(msg.param_type))
                broadcast(lambda mav: self.value_message(mav, p))
            except ParameterError as exc:
                notify(f"Param {name} refused: {exc}"[:50])
                link.send(self.value_message(link.mav, p))   # PX4: the unchanged value
        return True
