"""The vehicle side of the MAVLink mission protocol, as a socket-free state machine.

`MissionServer.handle(msg, reply)` consumes the mission messages (MISSION_COUNT, MISSION_ITEM_INT,
MISSION_ITEM, MISSION_REQUEST_LIST, MISSION_REQUEST_INT, MISSION_REQUEST, MISSION_CLEAR_ALL,
MISSION_ACK, MISSION_SET_CURRENT) and answers through `reply(message_object)`; the link that
received the message sends the answer back to its sender. `tick()` re-requests lost items and
abandons stalled transfers. Nothing here touches a socket, so every path is unit-testable.

Rules (mavlink.io mission protocol, with PX4's choices where it leaves room):
- An upload is staged and committed only when the last item has arrived and the whole list is
  valid: a failed, rejected, cancelled or abandoned upload leaves the stored mission as it was.
- A count of 0 clears; MISSION_CLEAR_ALL clears one type or all (255).
- Items out of sequence: a duplicate of an already received item is ignored (the request for
  the expected one is still pending); a jump ahead or past the count is INVALID_SEQUENCE.
- One upload at a time: while it runs, other partners' uploads and clears get MAV_MISSION_DENIED.
  Downloads only read, so every partner may download at any time (QGC on the GCS link and the
  offboard process both read the mission at start), each from a snapshot of its own.
- Re-request an item after `item_timeout` (spec: 250 ms), give up after `max_retries` (5) with
  MISSION_ACK(OPERATION_CANCELLED).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mav

from models.mavlink_ext import MissionCurrent, plan_id
from models.mission import (MissionItem, MissionResult, MissionType, Rejection, check_item, check_items,
                            item_from_message, item_to_message)
from models.px4 import Severity

Reply = Callable[[object], None]
log = logging.getLogger(__name__)

MISSION_PLANNER_COMPID = 190    # MAV_COMP_ID_MISSIONPLANNER: PX4 accepts it as a target too
STORED_TYPES = (int(MissionType.MISSION), int(MissionType.FENCE), int(MissionType.RALLY))


class Outbox:
    """Answers collected under the server's lock and sent after it (a reply may call back into us)."""

    def __init__(self, statustext: bool = True):
        self.statustext = statustext
        self.queue: list[tuple[Reply, object]] = []

    def send(self, reply: Reply, m) -> None:
        self.queue.append((reply, m))

    def ack(self, reply: Reply, partner: tuple[int, int], result: int, mission_type: int, reason: str = "") -> None:
        if reason and result != MissionResult.ACCEPTED:
            self.text(reply, reason)
        self.send(reply, mav.MAVLink_mission_ack_message(partner[0], partner[1], int(result), int(mission_type)))

    def text(self, reply: Reply, text: str) -> None:
        if self.statustext:
            data = ("Mission: " + text)[:50].encode("ascii", "replace")
            self.send(reply, mav.MAVLink_statustext_message(Severity.WARNING, data))

    def take(self) -> list[tuple[Reply, object]]:
        out, self.queue = self.queue, []
        return out


class Upload:
    """One partner's upload: request the items one by one, stage and check them. The server
    commits the staged list once `complete`, and abandons the upload on a returned Rejection."""

    def __init__(self, partner: tuple[int, int], mission_type: int, count: int, reply: Reply,
                 out: Outbox, clock: Callable[[], float]):
        self.partner, self.mission_type, self.count = partner, mission_type, count
        self.reply = reply             # where requests go: the link the partner spoke on last
        self.out, self.clock = out, clock
        self.int_mode = True           # request with MISSION_REQUEST_INT (else the float MISSION_REQUEST)
        self.items: list[MissionItem] = []
        self.last_request = 0.0
        self.retries = 0
        self.flipped = False           # switched request variant once after a NACK

    @property
    def next_seq(self) -> int:
        return len(self.items)

    @property
    def complete(self) -> bool:
        """Every item has arrived and the whole list passed the checks."""
        return self.next_seq == self.count

    def request_next(self) -> None:
        cls = mav.MAVLink_mission_request_int_message if self.int_mode else mav.MAVLink_mission_request_message
        self.out.send(self.reply, cls(self.partner[0], self.partner[1], self.next_seq, self.mission_type))
        self.last_request = self.clock()

    def on_item(self, msg, reply: Reply, mission_type: int) -> Rejection | None:
        """Stage an item (mission_type: the item's own) and ask for the next one."""
        self.reply = reply
        seq = int(msg.seq)
        if mission_type != self.mission_type:
            return Rejection(MissionResult.ERROR, f"item type {mission_type}, upload type {self.mission_type}")
        if seq < self.next_seq:
            return None   # a duplicate (answer to a re-request that crossed the item): the request stands
        if seq != self.next_seq:
            return Rejection(MissionResult.INVALID_SEQUENCE, f"got item {seq}, expected {self.next_seq}")
        self.int_mode = msg.get_type() == "MISSION_ITEM_INT"   # answer in the variant the partner speaks
        try:
            item = item_from_message(msg)
        except ValueError as e:
            return Rejection(e.args[1], e.args[0])
        bad = check_item(item, self.mission_type)
        if bad:
            return bad
        self.items.append(item)
        self.retries = 0
        if not self.complete:
            self.request_next()
            return None
        return check_items(self.items, self.mission_type)

    def on_nack(self, result: int, reply: Reply) -> bool:
        """A MISSION_ACK from the partner mid-upload. True if it only does not speak this request
        variant (MAVSDK NACKs the float MISSION_REQUEST): asked again in the other one, as PX4
        does. False: the partner cancelled."""
        if result != MissionResult.UNSUPPORTED or self.flipped:
            return False
        self.int_mode, self.flipped = not self.int_mode, True
        self.reply = reply
        self.request_next()
        return True

    def tick(self, item_timeout: float, max_retries: int) -> Rejection | None:
        """Re-request a lost item; give up after max_retries."""
        if self.clock() - self.last_request < item_timeout:
            return None
        if self.retries >= max_retries:
            return Rejection(MissionResult.OPERATION_CANCELLED, f"upload abandoned waiting for item {self.next_seq}")
        self.retries += 1
        self.request_next()
        return None


@dataclass
class _Download:
    partner: tuple[int, int]
    mission_type: int
    items: tuple[MissionItem, ...]  # a snapshot: a commit during the download cannot garble it
    last_activity: float


@dataclass(frozen=True)
class _Completed:
    """The last successful upload, to re-ACK a duplicate last item whose ACK was lost."""
    partner: tuple[int, int]
    mission_type: int
    last: MissionItem


class MissionServer:
    def __init__(self, sysid: int = 1, compid: int = 1, clock: Callable[[], float] = time.monotonic,
                 max_items: int = 2000, on_change: Callable[[int], None] | None = None,
                 on_set_current: Callable[[int], None] | None = None, item_timeout: float = 0.25,
                 max_retries: int = 5, download_timeout: float = 5.0, statustext: bool = True):
        self.sysid, self.compid = int(sysid), int(compid)
        self.clock = clock
        self.max_items = int(max_items)
        self.on_change = on_change
        self.on_set_current = on_set_current
        self.item_timeout = float(item_timeout)
        self.max_retries = int(max_retries)
        self.download_timeout = float(download_timeout)
        self._stores: dict[int, tuple[MissionItem, ...]] = {t: () for t in STORED_TYPES}
        self._ids: dict[int, int] = {t: 0 for t in STORED_TYPES}   # PX4's plan ids (models.mavlink_ext)
        self._current = 0
        self._upload: Upload | None = None
        self._downloads: dict[tuple[int, int], _Download] = {}
        self._completed: _Completed | None = None
        self._lock = threading.RLock()   # the vehicle may read items() from another thread
        self._out = Outbox(statustext)
        self._changed: list[int] = []
        self._current_set: list[int] = []
        self._handlers = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_ACK": self._on_ack,
            "MISSION_SET_CURRENT": self._on_set_current,
        }

    # --- public state -------------------------------------------------------------------------

    def items(self, mission_type: int = 0) -> list[MissionItem]:
        with self._lock:
            return list(self._stores.get(int(mission_type), ()))

    def count(self, mission_type: int = 0) -> int:
        """len(items(mission_type)) without copying the list (the vehicle's status reads it)."""
        with self._lock:
            return len(self._stores.get(int(mission_type), ()))

    def plan_id(self, mission_type: int = 0) -> int:
        """The stored plan's id as PX4 reports it (MISSION_CURRENT.mission_id / fence_id /
        rally_points_id): a CRC32 of its items, 0 when empty; it changes with every new plan."""
        return self._ids.get(int(mission_type), 0)

    @property
    def current_seq(self) -> int:
        return self._current

    @property
    def busy(self) -> bool:
        """An upload or download is in progress."""
        return self._upload is not None or bool(self._downloads)

    def set_current(self, seq: int) -> bool:
        """Make `seq` the current mission item (False if out of range: nothing changes)."""
        with self._lock:
            if not 0 <= int(seq) < len(self._stores[0]):
                return False
            self._current = int(seq)
        return True

    def mission_current_message(self, mission_state: int | None = None, mission_mode: int = 0):
        """MISSION_CURRENT for the vehicle's 1 Hz stream (total = UINT16_MAX when empty, as PX4), with
        the plan ids of the MAVLink 2 extensions (mission_id, fence_id, rally_points_id)."""
        n = len(self._stores[0])
        if mission_state is None:
            mission_state = mav.MISSION_STATE_NO_MISSION if n == 0 else mav.MISSION_STATE_NOT_STARTED
        ids = self._ids
        return MissionCurrent(self._current, n if n else 65535, mission_state, mission_mode,
                              ids[MissionType.MISSION], ids[MissionType.FENCE], ids[MissionType.RALLY])

    # --- input --------------------------------------------------------------------------------

    def handle(self, msg, reply: Reply) -> bool:
        """Consume a mission message addressed to this vehicle; True if it was one."""
        handler = self._handlers.get(msg.get_type())
        if handler is None or not self._addressed_to_me(msg):
            return False
        with self._lock:
            try:
                handler(msg, reply)
            except Exception as e:   # a bug or a message no check foresaw: refuse it, keep flying
                self._upload = None                    # staged items dropped: stored mission intact
                self._downloads.pop(self._partner(msg), None)
                log.exception("mission protocol: %s failed", msg.get_type())
                self._out.ack(reply, self._partner(msg), MissionResult.ERROR, self._mtype(msg),
                              f"internal error: {type(e).__name__}")
        self._flush()
        return True

    def tick(self) -> None:
        """Call often (>= 20 Hz): re-requests lost items, abandons dead transfers."""
        with self._lock:
            self._tick_upload()
            self._tick_download()
        self._flush()

    # --- plumbing -----------------------------------------------------------------------------

    def _addressed_to_me(self, msg) -> bool:
        ts = getattr(msg, "target_system", self.sysid)
        tc = getattr(msg, "target_component", self.compid)
        return ts in (self.sysid, 0) and tc in (self.compid, 0, MISSION_PLANNER_COMPID)

    def _flush(self) -> None:
        """Send replies and fire callbacks outside the lock (they may call back into us)."""
        with self._lock:
            out = self._out.take()
            changed, self._changed = self._changed, []
            current_set, self._current_set = self._current_set, []
        for reply, m in out:
            reply(m)
        if self.on_change:
            for t in changed:
                self.on_change(t)
        if self.on_set_current:
            for seq in current_set:
                self.on_set_current(seq)

    @staticmethod
    def _partner(msg) -> tuple[int, int]:
        return (msg.get_srcSystem(), msg.get_srcComponent())

    @staticmethod
    def _mtype(msg) -> int:
        return int(getattr(msg, "mission_type", 0) or 0)

    def _busy_with_other(self, partner: tuple[int, int]) -> bool:
        """Another partner's upload is in progress (it must not be mixed up or cleared under it)."""
        return self._upload is not None and self._upload.partner != partner

    def _deny(self, msg, reply: Reply) -> None:
        busy = self._upload.partner
        self._out.ack(reply, self._partner(msg), MissionResult.DENIED, self._mtype(msg),
                  f"busy with an upload from {busy[0]}/{busy[1]}")

    def _commit(self, mission_type: int, items: tuple[MissionItem, ...]) -> None:
        self._stores[mission_type] = items
        self._ids[mission_type] = plan_id(items)
        if mission_type == MissionType.MISSION:
            marked = [it.seq for it in items if it.current]
            self._current = marked[0] if marked else 0
        self._changed.append(mission_type)

    # --- upload -------------------------------------------------------------------------------

    def _on_count(self, msg, reply: Reply) -> None:
        partner, mtype, count = self._partner(msg), self._mtype(msg), int(msg.count)
        if self._busy_with_other(partner):
            return self._deny(msg, reply)
        self._upload = None                    # a new count from the partner restarts its transfer
        self._downloads.pop(partner, None)
        if mtype not in STORED_TYPES:
            return self._out.ack(reply, partner, MissionResult.UNSUPPORTED, mtype, f"mission type {mtype} unsupported")
        if count > self.max_items:
            return self._out.ack(reply, partner, MissionResult.NO_SPACE, mtype,
                             f"{count} items, max {self.max_items}")
        if count == 0:
            self._clear(mtype)
            return self._out.ack(reply, partner, MissionResult.ACCEPTED, mtype)
        self._completed = None
        self._upload = Upload(partner, mtype, count, reply, self._out, self.clock)
        self._upload.request_next()

    def _abort_upload(self, bad: Rejection) -> None:
        up, self._upload = self._upload, None
        self._out.ack(up.reply, up.partner, bad.result, up.mission_type, bad.reason)

    def _on_item(self, msg, reply: Reply) -> None:
        partner, up = self._partner(msg), self._upload
        if up is None:
            return self._item_outside_upload(msg, reply)
        if up.partner != partner:
            return self._deny(msg, reply)
        bad = up.on_item(msg, reply, self._mtype(msg))
        if bad:
            return self._abort_upload(bad)
        if up.complete:
            self._upload = None
            self._commit(up.mission_type, tuple(up.items))
            self._completed = _Completed(partner, up.mission_type, up.items[-1])
            self._out.ack(reply, partner, MissionResult.ACCEPTED, up.mission_type)

    def _item_outside_upload(self, msg, reply: Reply) -> None:
        partner, done = self._partner(msg), self._completed
        if done and done.partner == partner and done.mission_type == self._mtype(msg) and int(msg.seq) == done.last.seq:
            # Our ACK was lost and the partner re-sent the last item: ACK again, change nothing.
            return self._out.ack(reply, partner, MissionResult.ACCEPTED, done.mission_type)
        self._out.ack(reply, partner, MissionResult.ERROR, self._mtype(msg), "item without an upload (send MISSION_COUNT)")

    def _tick_upload(self) -> None:
        bad = self._upload.tick(self.item_timeout, self.max_retries) if self._upload is not None else None
        if bad:
            self._abort_upload(bad)

    # --- download -----------------------------------------------------------------------------

    def _on_request_list(self, msg, reply: Reply) -> None:
        partner, mtype = self._partner(msg), self._mtype(msg)
        if mtype not in STORED_TYPES:
            return self._out.ack(reply, partner, MissionResult.UNSUPPORTED, mtype, f"mission type {mtype} unsupported")
        if self._upload is not None and self._upload.partner == partner:
            self._upload = None        # the partner gave up its own upload: old mission stays
        items = self._stores[mtype]
        self._downloads.pop(partner, None)
        if items:
            self._downloads[partner] = _Download(partner, mtype, items, self.clock())
        self._out.send(reply, mav.MAVLink_mission_count_message(partner[0], partner[1], len(items), mtype))

    def _on_request(self, msg, reply: Reply) -> None:
        partner, mtype, seq = self._partner(msg), self._mtype(msg), int(msg.seq)
        if self._upload is not None and self._upload.partner == partner:
            return self._out.ack(reply, partner, MissionResult.ERROR, mtype, "item request during your upload")
        if mtype not in STORED_TYPES:
            return self._out.ack(reply, partner, MissionResult.UNSUPPORTED, mtype, f"mission type {mtype} unsupported")
        down = self._downloads.get(partner)
        if down is not None and down.mission_type != mtype:
            return self._out.ack(reply, partner, MissionResult.ERROR, mtype,
                             f"request for type {mtype} in a type-{down.mission_type} download")
        # Without a download (a GCS reading one item directly) serve from the store.
        items = down.items if down is not None else self._stores[mtype]
        if not 0 <= seq < len(items):
            return self._out.ack(reply, partner, MissionResult.INVALID_SEQUENCE, mtype,
                             f"request for item {seq} of {len(items)}")
        if down is not None:
            down.last_activity = self.clock()
        item = items[seq]
        if mtype == MissionType.MISSION:
            item = item.with_seq(seq, current=int(seq == self._current))
        self._out.send(reply, item_to_message(item, partner[0], partner[1],
                                          int_variant=msg.get_type() == "MISSION_REQUEST_INT"))

    def _tick_download(self) -> None:
        now = self.clock()
        for partner, down in list(self._downloads.items()):
            if now - down.last_activity > self.download_timeout:
                del self._downloads[partner]   # the GCS went away: nothing to undo

    # --- clear, ack, set current --------------------------------------------------------------

    def _clear(self, mission_type: int) -> None:
        types = STORED_TYPES if mission_type == MissionType.ALL else (mission_type,)
        for t in types:
            if self._stores[t]:
                self._commit(t, ())
            if t == MissionType.MISSION:
                self._current = 0

    def _on_clear_all(self, msg, reply: Reply) -> None:
        partner, mtype = self._partner(msg), self._mtype(msg)
        if self._busy_with_other(partner):
            return self._deny(msg, reply)
        if mtype not in STORED_TYPES and mtype != MissionType.ALL:
            return self._out.ack(reply, partner, MissionResult.UNSUPPORTED, mtype, f"mission type {mtype} unsupported")
        self._upload = None                    # (its own: another's would have been denied)
        self._downloads.pop(partner, None)
        self._clear(mtype)
        self._out.ack(reply, partner, MissionResult.ACCEPTED, mtype)

    def _on_ack(self, msg, reply: Reply) -> None:
        partner = self._partner(msg)
        if partner in self._downloads:
            del self._downloads[partner]   # end of a download (ACCEPTED) or the GCS cancelled it
        elif self._upload is not None and self._upload.partner == partner:
            if self._upload.on_nack(int(msg.type), reply):
                return
            self._upload = None        # the GCS cancelled its upload: the stored mission stays
            self._out.text(reply, f"upload cancelled by the ground station ({int(msg.type)})")

    def _on_set_current(self, msg, reply: Reply) -> None:
        seq = int(msg.seq)
        if not self.set_current(seq):
            self._out.text(reply, f"set current {seq} out of range (0..{len(self._stores[0]) - 1})")
        else:
            self._current_set.append(seq)
        self._out.send(reply, self.mission_current_message())
