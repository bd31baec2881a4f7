"""The ground-station side of the MAVLink mission protocol over a pymavlink connection.

`MissionClient(conn).upload(items, mission_type)`, `.download(mission_type)`, `.clear(mission_type)`.
Each step waits `timeout` seconds for the vehicle and retries `retries` times (the protocol: the
GCS re-sends MISSION_COUNT / the last item / the request it is waiting on); a vehicle that rejects
raises `MissionRejected` naming the MAV_MISSION_RESULT in words, one that stays silent raises
`MissionTimeout`.

Lockstep: `on_wait()` is called on every poll while waiting (the offboard process sends its
TIMESYNC acks there so simulated time advances) and `on_message(msg)` receives every message
that is not part of the transfer (telemetry keeps flowing to whoever needs it).

Used by tools/mission_cmd.py and the offboard process. Set MAVLINK20=1 before importing mavutil.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

from pymavlink.dialects.v20 import common as mav

from models.mission import MissionItem, MissionResult, item_from_message, item_to_message, result_words

MISSION_REPLIES = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_COUNT",
                   "MISSION_ITEM_INT", "MISSION_ITEM")


class MissionError(RuntimeError):
    """A mission transfer that did not succeed."""


class MissionRejected(MissionError):
    def __init__(self, action: str, result: int):
        self.result = int(result)
        super().__init__(f"{action} rejected by the vehicle: {result_words(result)}")


class MissionTimeout(MissionError):
    pass


@dataclass
class MissionClient:
    conn: object                          # a pymavlink mavfile (mavutil.mavlink_connection)
    target_system: int = 1
    target_component: int = 1
    timeout: float = 1.0                  # s per step before re-sending (MAVSDK uses 0.5 s)
    retries: int = 5
    on_wait: Callable[[], None] | None = None
    on_message: Callable[[object], None] | None = None
    poll: float = 0.02                    # s; how often on_wait runs while nothing arrives
    clock: Callable[[], float] = time.monotonic

    # --- the three operations -----------------------------------------------------------------

    def upload(self, items: Sequence[MissionItem], mission_type: int = 0) -> int:
        """Upload items (seq 0..n-1) as `mission_type`; returns the MISSION_ACK result (0)."""
        items = list(items)
        for i, it in enumerate(items):
            if it.seq != i or it.mission_type != mission_type:
                raise MissionError(f"item {i}: seq {it.seq} / mission_type {it.mission_type}; "
                                   f"expected seq {i} and type {mission_type} (renumber before uploading)")
        mav_ = self.conn.mav
        send_count = lambda: mav_.send(mav.MAVLink_mission_count_message(
            self.target_system, self.target_component, len(items), mission_type))
        send_count()
        last_sent: list[int] = []         # the seq of the last item sent, for re-sending on timeout

        def resend() -> None:
            if not last_sent:
                send_count()
            else:
                self._send_item(items[last_sent[0]], int_variant=True)

        while True:
            m = self._wait(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), mission_type, resend,
                           f"uploading {len(items)} items (type {mission_type})")
            if m.get_type() == "MISSION_ACK":
                if m.type != MissionResult.ACCEPTED:
                    raise MissionRejected("upload", m.type)
                if not items or (last_sent and last_sent[0] == len(items) - 1):
                    return int(m.type)
                continue                  # an ACK left over from an earlier transfer
            if not 0 <= m.seq < len(items):
                self._ack(MissionResult.INVALID_SEQUENCE, mission_type)
                raise MissionError(f"vehicle requested item {m.seq} of {len(items)}: upload cancelled")
            self._send_item(items[m.seq], int_variant=m.get_type() == "MISSION_REQUEST_INT")
            last_sent[:] = [m.seq]

    def download(self, mission_type: int = 0) -> list[MissionItem]:
        """The vehicle's stored items of `mission_type`."""
        mav_ = self.conn.mav
        send_list = lambda: mav_.send(mav.MAVLink_mission_request_list_message(
            self.target_system, self.target_component, mission_type))
        send_list()
        m = self._wait(("MISSION_COUNT", "MISSION_ACK"), mission_type, send_list, f"requesting the type-{mission_type} list")
        if m.get_type() == "MISSION_ACK":
            raise MissionRejected("download", m.type)
        items: list[MissionItem] = []
        for seq in range(m.count):
            send_req = lambda: mav_.send(mav.MAVLink_mission_request_int_message(
                self.target_system, self.target_component, seq, mission_type))
            send_req()
            while True:
                r = self._wait(("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"), mission_type, send_req,
                               f"downloading item {seq} of {m.count}")
                if r.get_type() == "MISSION_ACK":
                    raise MissionRejected("download", r.type)
                if r.seq == seq:
                    break                 # else: a late duplicate of an earlier item
            items.append(item_from_message(r))
        self._ack(MissionResult.ACCEPTED, mission_type)
        return items

    def clear(self, mission_type: int = 0) -> int:
        """MISSION_CLEAR_ALL for one type (255 = all); returns the ACK result (0)."""
        send = lambda: self.conn.mav.send(mav.MAVLink_mission_clear_all_message(
            self.target_system, self.target_component, mission_type))
        send()
        m = self._wait(("MISSION_ACK",), mission_type, send, f"clearing type {mission_type}")
        if m.type != MissionResult.ACCEPTED:
            raise MissionRejected("clear", m.type)
        return int(m.type)

    # --- plumbing -----------------------------------------------------------------------------

    def _send_item(self, item: MissionItem, int_variant: bool) -> None:
        self.conn.mav.send(item_to_message(item, self.target_system, self.target_component, int_variant=int_variant))

    def _ack(self, result: int, mission_type: int) -> None:
        self.conn.mav.send(mav.MAVLink_mission_ack_message(self.target_system, self.target_component,
                                                           int(result), mission_type))

    def _is_reply(self, m, types: tuple[str, ...], mission_type: int) -> bool:
        if m.get_type() not in types:
            return False
        if (m.get_srcSystem(), m.get_srcComponent()) != (self.target_system, self.target_component):
            return False
        me = self.conn.mav.srcSystem
        if getattr(m, "target_system", me) not in (me, 0):
            return False
        # ACKs of MISSION_CLEAR_ALL(255) carry 255; otherwise the type must be the one we asked for.
        return int(getattr(m, "mission_type", 0) or 0) == mission_type

    def _wait(self, types: tuple[str, ...], mission_type: int, resend: Callable[[], None], doing: str):
        """The next reply of one of `types`, re-sending on each timeout; raises MissionTimeout."""
        for attempt in range(self.retries + 1):
            if attempt:
                resend()
            deadline = self.clock() + self.timeout
            while self.clock() < deadline:
                if self.on_wait:
                    self.on_wait()
                m = self.conn.recv_match(blocking=True, timeout=self.poll)
                if m is None or m.get_type() == "BAD_DATA":
                    continue
                if self._is_reply(m, types, mission_type):
                    return m
                if self.on_message and m.get_type() not in MISSION_REPLIES:
                    self.on_message(m)
        raise MissionTimeout(f"no answer from vehicle {self.target_system}/{self.target_component} while {doing} "
                             f"({self.retries + 1} x {self.timeout:g} s): is the vehicle running and the connection right?")


def as_sent(items: Sequence[MissionItem], target_system: int = 1, target_component: int = 1) -> list[MissionItem]:
    """The items as a vehicle receives them from ``MissionClient.upload``: each through its
    MISSION_ITEM_INT frame, packed and decoded by pymavlink (float32 params and z, integer x/y),
    so they are the items a download of that stored plan returns."""
    enc = mav.MAVLink(None, srcSystem=1, srcComponent=191)
    out = []
    for it in items:
        frame = item_to_message(it, target_system, target_component, int_variant=True).pack(enc)
        out.append(item_from_message(enc.decode(bytearray(frame))))
    return out


class PlanWatch:
    """Has the vehicle's stored mission changed since we downloaded it?

    PX4 announces its plan in MISSION_CURRENT: ``mission_id`` (a MAVLink 2 extension, a CRC32 of
    the items: models.mavlink_ext.plan_id) and ``total`` (65535 when empty). After a download the
    expected announcement is (plan_id(items), len(items)); any other means an upload (or a clear)
    by someone else: download again. A vehicle that computes its ids differently, or sends no
    mission_id (decoded as 0), would look changed for ever: when a download brings the same items
    back, the announcement it made (if its total agrees) is taken as that vehicle's word for them
    (one extra download, then quiet; without mission_id only a change of the item count is
    noticed).
    """

    def __init__(self) -> None:
        self.items: list[MissionItem] | None = None
        self.expected: tuple[int, int] | None = None
        self._accepted: tuple[int, int] | None = None
        self.last_was_new = False     # the last download brought other items than the one before

    def downloaded(self, items: list[MissionItem], announced: tuple[int, int] | None) -> bool:
        """Record a download (``announced``: the vehicle's MISSION_CURRENT (mission_id, total) now).
        True if the items differ from the previous download's."""
        from models.mavlink_ext import plan_id
        items = list(items)
        new_id = plan_id(items)
        same = self.items is not None and plan_id(self.items) == new_id and len(self.items) == len(items)
        self.items = items
        self.expected = (new_id, len(items) if items else 65535)
        # the vehicle's own word for these items, if it agrees about their number (a stale
        # announcement of another plan does not; it is followed by the right one)
        self._accepted = announced if same and announced is not None and announced[1] == self.expected[1] else None
        self.last_was_new = not same
        return not same

    def changed(self, announced: tuple[int, int] | None) -> bool:
        """True if the vehicle now announces a plan other than the downloaded one."""
        if self.expected is None or announced is None:
            return False
        return announced != self.expected and announced != self._accepted
