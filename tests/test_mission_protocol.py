"""sitl.mission_protocol.MissionServer: the vehicle-side mission state machine, without sockets.

Every message goes through real MAVLink 2 encoding and decoding (both ways), so the server sees
what a link would hand it and its replies are known to pack.
"""
from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mav

from models.px4 import Cmd
from models.mission import (Frame, MissionItem, MissionResult, global_item, item_from_message, item_to_message,
                            local_item)
from sitl.mission_protocol import MissionServer

GCS = (255, 190)
OTHER = (254, 190)


def through_wire(m):
    """A message as the receiver decodes it (float32 fields rounded and all)."""
    return mav.MAVLink(None).decode(bytearray(m.pack(mav.MAVLink(None, srcSystem=255, srcComponent=190))))


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class Wire:
    """A ground station talking to one MissionServer; records the decoded replies."""

    def __init__(self, server: MissionServer, src=GCS):
        self.server = server
        self.src = src
        self.tx = mav.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        self.vehicle_tx = mav.MAVLink(None, srcSystem=server.sysid, srcComponent=server.compid)
        self.rx = mav.MAVLink(None)
        self.replies: list = []

    def _reply(self, m) -> None:
        self.replies.append(self.rx.decode(bytearray(m.pack(self.vehicle_tx))))

    def send(self, m) -> bool:
        return self.server.handle(self.rx.decode(bytearray(m.pack(self.tx))), self._reply)

    def take(self, kind: str | None = None) -> list:
        """Replies since the last take: all but STATUSTEXT (None), only `kind`, or all ("")."""
        out, self.replies = self.replies, []
        if kind == "":
            return out
        return [r for r in out if (r.get_type() == kind if kind else r.get_type() != "STATUSTEXT")]

    def one(self):
        got = self.take()
        assert len(got) == 1, [g.get_type() for g in got]
        return got[0]

    # --- the ground-station side of the protocol, step by step ---
    def count(self, n: int, mtype: int = 0) -> None:
        self.send(mav.MAVLink_mission_count_message(1, 1, n, mtype))

    def item(self, it: MissionItem, int_variant: bool = True) -> None:
        self.send(item_to_message(it, 1, 1, int_variant=int_variant))

    def upload(self, items: list[MissionItem], mtype: int = 0, int_variant: bool = True):
        """Answer every request; returns the final MISSION_ACK."""
        self.count(len(items), mtype)
        for _ in range(len(items) + 1):
            r = self.one()
            if r.get_type() == "MISSION_ACK":
                return r
            assert r.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST")
            assert r.mission_type == mtype and (r.target_system, r.target_component) == self.src
            self.item(items[r.seq], int_variant)
        raise AssertionError("no MISSION_ACK")

    def download(self, mtype: int = 0, int_variant: bool = True) -> list[MissionItem]:
        from models.mission import item_from_message
        self.send(mav.MAVLink_mission_request_list_message(1, 1, mtype))
        c = self.one()
        assert c.get_type() == "MISSION_COUNT" and c.mission_type == mtype
        out = []
        for seq in range(c.count):
            cls = mav.MAVLink_mission_request_int_message if int_variant else mav.MAVLink_mission_request_message
            self.send(cls(1, 1, seq, mtype))
            m = self.one()
            assert m.get_type() == ("MISSION_ITEM_INT" if int_variant else "MISSION_ITEM")
            out.append(item_from_message(m))
        self.send(mav.MAVLink_mission_ack_message(1, 1, 0, mtype))
        assert self.take() == []
        return out


def mission_global() -> list[MissionItem]:
    return [
        global_item(0, Cmd.NAV_TAKEOFF, 47.3977420, 8.5455940, 10.0, current=1),
        global_item(1, Cmd.NAV_WAYPOINT, 47.3980, 8.5460, 12.5, params=(1.0, 0.5, 0.0, math.nan)),
        MissionItem(2, Frame.MISSION, Cmd.DO_CHANGE_SPEED, 0, 1, 1.0, 4.0, -1.0, 0.0),
        global_item(3, Cmd.NAV_LOITER_TIME, 47.3981, 8.5461, 15.0, params=(3.0, 0.0, 2.0, 0.0)),
        MissionItem(4, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH, 0, 1),
        global_item(5, Cmd.NAV_LAND, 47.3977, 8.5456, 0.0),
    ]


def mission_local() -> list[MissionItem]:
    return [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -5.0, current=1),
        local_item(1, Cmd.NAV_WAYPOINT, 12.5, -3.25, -6.0),
        local_item(2, Cmd.NAV_LAND, 12.5, -3.25, 0.0),
    ]


def fence() -> list[MissionItem]:
    pts = [(47.39, 8.54), (47.40, 8.54), (47.40, 8.55)]
    poly = [global_item(i, Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION, la, lo, 0.0, params=(3, 0, 0, 0),
                        frame=Frame.GLOBAL, mission_type=1) for i, (la, lo) in enumerate(pts)]
    return poly + [global_item(3, Cmd.NAV_FENCE_CIRCLE_EXCLUSION, 47.398, 8.546, 0.0, params=(20, 0, 0, 0),
                               frame=Frame.GLOBAL, mission_type=1)]


def rally() -> list[MissionItem]:
    return [global_item(0, Cmd.NAV_RALLY_POINT, 47.3979, 8.5457, 15.0, params=(0, 0, 0, 0),
                        frame=Frame.GLOBAL_RELATIVE_ALT, mission_type=2)]


@pytest.fixture
def rig():
    clock = Clock()
    changes: list[int] = []
    server = MissionServer(sysid=1, compid=1, clock=clock, max_items=20, on_change=changes.append)
    return server, Wire(server), clock, changes


def stored(rig, items, mtype=0):
    """Upload `items` successfully and forget the change notifications."""
    server, gcs, _, changes = rig
    assert gcs.upload(items, mtype).type == MissionResult.ACCEPTED
    assert server.items(mtype) == items
    changes.clear()


# --- round trips ----------------------------------------------------------------------------

@pytest.mark.parametrize("make", [mission_global, mission_local])
@pytest.mark.parametrize("int_variant", [True, False])
def test_upload_download_round_trip(rig, make, int_variant):
    server, gcs, _, changes = rig
    items = make()
    if not int_variant:
        # The float variant carries lat/lon as float32 degrees (about 0.4 m at 47 deg): what the
        # vehicle stores is the item as that wire can say it, within one float32 step.
        wired = [item_from_message(through_wire(item_to_message(it, 1, 1, int_variant=False))) for it in items]
        assert all(abs(w.x - it.x) <= 40 and abs(w.y - it.y) <= 40 for w, it in zip(wired, items))
        items = wired
    ack = gcs.upload(items, int_variant=int_variant)
    assert ack.type == MissionResult.ACCEPTED and ack.mission_type == 0
    assert (ack.target_system, ack.target_component) == GCS
    assert server.items(0) == items and changes == [0] and not server.busy
    assert gcs.download(int_variant=int_variant) == items
    assert not server.busy


@pytest.mark.parametrize("mtype, make", [(1, fence), (2, rally)])
def test_fence_and_rally_are_stored_and_returned(rig, mtype, make):
    server, gcs, _, changes = rig
    stored(rig, mission_global())
    assert gcs.upload(make(), mtype).type == MissionResult.ACCEPTED
    assert changes == [mtype] and server.items(mtype) == make()
    assert gcs.download(mtype) == make()
    assert server.items(0) == mission_global()      # the other types are untouched


def test_empty_download_and_count_zero_clears(rig):
    server, gcs, _, changes = rig
    assert gcs.download(2) == []
    stored(rig, mission_global())
    assert gcs.upload([], 0).type == MissionResult.ACCEPTED
    assert server.items(0) == [] and changes == [0]


def test_clear_all_one_type_and_all_types(rig):
    server, gcs, _, changes = rig
    stored(rig, mission_global())
    stored(rig, fence(), 1)
    stored(rig, rally(), 2)
    gcs.send(mav.MAVLink_mission_clear_all_message(1, 1, 1))
    ack = gcs.one()
    assert (ack.get_type(), ack.type, ack.mission_type) == ("MISSION_ACK", 0, 1)
    assert server.items(1) == [] and server.items(0) == mission_global() and changes == [1]
    gcs.send(mav.MAVLink_mission_clear_all_message(1, 1, 255))
    assert gcs.one().type == MissionResult.ACCEPTED
    assert server.items(0) == server.items(2) == [] and changes == [1, 0, 2]


def test_download_marks_the_current_item_and_set_current(rig):
    server, gcs, _, _ = rig
    stored(rig, mission_global())
    seen = []
    server.on_set_current = seen.append
    gcs.send(mav.MAVLink_mission_set_current_message(1, 1, 3))
    cur = gcs.one()
    assert cur.get_type() == "MISSION_CURRENT" and cur.seq == 3 and cur.total == 6 and seen == [3]
    assert server.current_seq == 3
    assert [it.current for it in gcs.download()] == [0, 0, 0, 1, 0, 0]
    gcs.send(mav.MAVLink_mission_set_current_message(1, 1, 6))    # out of range: unchanged
    got = gcs.take("")                                              # everything, STATUSTEXT too
    assert [g.get_type() for g in got] == ["STATUSTEXT", "MISSION_CURRENT"]
    assert "out of range" in got[0].text and got[1].seq == 3 and seen == [3]
    assert server.current_seq == 3 and not server.set_current(-1)


def test_messages_for_another_vehicle_are_not_handled(rig):
    server, gcs, _, _ = rig
    assert gcs.send(mav.MAVLink_mission_count_message(2, 1, 3, 0)) is False
    assert gcs.send(mav.MAVLink_mission_request_list_message(1, 42, 0)) is False
    assert gcs.send(mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)) is False
    assert gcs.take() == [] and not server.busy


# --- every rejection leaves the stored mission as it was -----------------------------------

def bad_item(seq: int, **kw) -> MissionItem:
    base = global_item(seq, Cmd.NAV_WAYPOINT, 47.3980, 8.5460, 12.0)
    return MissionItem(**{**base.__dict__, **kw})


REJECTIONS = [
    ("unsupported frame", bad_item(1, frame=int(Frame.LOCAL_ENU), x=0, y=0), MissionResult.UNSUPPORTED_FRAME),
    ("speed in a position frame", bad_item(1, command=int(Cmd.DO_CHANGE_SPEED), param1=1.0, param2=3.0),
     MissionResult.UNSUPPORTED_FRAME),
    ("unsupported command", bad_item(1, command=31000), MissionResult.UNSUPPORTED),
    ("fence command in a mission", bad_item(1, command=int(Cmd.NAV_FENCE_CIRCLE_INCLUSION), param1=5.0),
     MissionResult.UNSUPPORTED),
    ("negative hold time", bad_item(1, param1=-2.0), MissionResult.INVALID_PARAM1),
    ("negative acceptance radius", bad_item(1, param2=-1.0), MissionResult.INVALID_PARAM2),
    ("infinite param3", bad_item(1, param3=math.inf), MissionResult.INVALID_PARAM3),
    ("latitude out of range", bad_item(1, x=950_000_000), MissionResult.INVALID_PARAM5_X),
    ("longitude out of range", bad_item(1, y=1_850_000_000), MissionResult.INVALID_PARAM6_Y),
    ("altitude NaN", bad_item(1, z=math.nan), MissionResult.INVALID_PARAM7),
    ("below home", bad_item(1, z=-3.0), MissionResult.INVALID_PARAM7),
    ("autocontinue 3", bad_item(1, autocontinue=3), MissionResult.INVALID),
    ("mission type mismatch", bad_item(1, mission_type=2), MissionResult.ERROR),
    ("sequence jump", bad_item(2), MissionResult.INVALID_SEQUENCE),
]


@pytest.mark.parametrize("what, item, result", REJECTIONS, ids=[r[0] for r in REJECTIONS])
def test_rejected_item_keeps_the_stored_mission(rig, what, item, result):
    server, gcs, _, changes = rig
    old = mission_local()
    stored(rig, old)
    gcs.count(3)
    assert gcs.one().seq == 0
    gcs.item(bad_item(0, current=1))
    assert gcs.one().seq == 1
    gcs.item(item)
    ack = gcs.one()
    assert (ack.get_type(), ack.type, ack.mission_type) == ("MISSION_ACK", result, 0), what
    assert server.items(0) == old and changes == [] and not server.busy
    assert server.current_seq == 0
    assert gcs.download() == old
    assert gcs.upload(mission_global()).type == MissionResult.ACCEPTED    # and the next upload works


def test_float_variant_nan_latitude_is_invalid_param5(rig):
    server, gcs, _, _ = rig
    stored(rig, mission_local())
    gcs.count(1)
    gcs.one()
    gcs.send(mav.MAVLink_mission_item_message(1, 1, 0, 3, 16, 1, 1, 0, 0, 0, 0, math.nan, 8.5, 10.0, 0))
    assert gcs.one().type == MissionResult.INVALID_PARAM5_X
    assert server.items(0) == mission_local()


def test_too_many_items(rig):
    server, gcs, _, changes = rig
    stored(rig, mission_global())
    gcs.count(21)
    got = gcs.take("")
    assert [g.get_type() for g in got] == ["STATUSTEXT", "MISSION_ACK"]
    assert "max 20" in got[0].text and got[1].type == MissionResult.NO_SPACE
    assert server.items(0) == mission_global() and changes == [] and not server.busy


@pytest.mark.parametrize("mtype", [3, 255])
def test_unsupported_mission_type(rig, mtype):
    server, gcs, _, _ = rig
    stored(rig, mission_global())
    gcs.count(2, mtype)
    assert gcs.one().type == MissionResult.UNSUPPORTED
    gcs.send(mav.MAVLink_mission_request_list_message(1, 1, mtype))
    assert gcs.one().type == MissionResult.UNSUPPORTED
    assert server.items(0) == mission_global()


def test_item_past_the_count_is_a_bad_sequence(rig):
    server, gcs, _, _ = rig
    stored(rig, mission_global())
    gcs.count(1)
    gcs.one()
    gcs.item(bad_item(5, current=1))
    assert gcs.one().type == MissionResult.INVALID_SEQUENCE
    assert server.items(0) == mission_global()


def test_incomplete_fence_polygon_rejected_at_commit(rig):
    server, gcs, _, changes = rig
    stored(rig, fence(), 1)
    half = [MissionItem(**{**f.__dict__, "param1": 4.0}) for f in fence()[:3]]   # says 4 vertices, has 3
    assert gcs.upload(half, 1).type == MissionResult.INVALID_PARAM1
    assert server.items(1) == fence() and changes == []


def test_item_without_an_upload_is_an_error(rig):
    server, gcs, _, _ = rig
    stored(rig, mission_global())
    gcs.take()
    gcs.item(bad_item(0))
    assert gcs.one().type == MissionResult.ERROR
    assert server.items(0) == mission_global()


def test_request_out_of_range_and_wrong_type(rig):
    server, gcs, _, _ = rig
    stored(rig, mission_global())
    gcs.send(mav.MAVLink_mission_request_list_message(1, 1, 0))
    assert gcs.one().count == 6
    gcs.send(mav.MAVLink_mission_request_int_message(1, 1, 6, 0))
    assert gcs.one().type == MissionResult.INVALID_SEQUENCE
    gcs.send(mav.MAVLink_mission_request_int_message(1, 1, 0, 1))
    assert gcs.one().type == MissionResult.ERROR
    gcs.send(mav.MAVLink_mission_request_int_message(1, 1, 5, 0))   # the download still works
    assert gcs.one().seq == 5


def test_second_partner_is_denied_and_the_upload_goes_on(rig):
    server, gcs, _, changes = rig
    other = Wire(server, src=OTHER)
    stored(rig, mission_local())
    items = mission_global()
    gcs.count(len(items))
    assert gcs.one().seq == 0
    for send in (lambda: other.count(2), lambda: other.item(items[0]),
                 lambda: other.send(mav.MAVLink_mission_clear_all_message(1, 1, 255))):
        send()
        ack = other.one()
        assert ack.type == MissionResult.DENIED and (ack.target_system, ack.target_component) == OTHER
    assert other.download() == mission_local()       # reading is never denied
    assert gcs.take() == [] and server.items(0) == mission_local()
    for it in items:
        gcs.item(it)
        r = gcs.one()
    assert r.get_type() == "MISSION_ACK" and r.type == MissionResult.ACCEPTED
    assert server.items(0) == items


def test_ground_station_cancel_keeps_the_stored_mission(rig):
    server, gcs, _, changes = rig
    stored(rig, mission_local())
    gcs.count(6)
    gcs.one()
    gcs.item(mission_global()[0])
    gcs.one()
    gcs.send(mav.MAVLink_mission_ack_message(1, 1, MissionResult.OPERATION_CANCELLED, 0))
    assert gcs.take() == [] and not server.busy
    assert server.items(0) == mission_local() and changes == []


# --- re-requests and timeouts ---------------------------------------------------------------

def test_lost_item_is_re_requested_then_the_upload_is_abandoned(rig):
    server, gcs, clock, changes = rig
    stored(rig, mission_local())
    gcs.count(6)
    assert gcs.one().seq == 0
    gcs.item(mission_global()[0])
    assert gcs.one().seq == 1
    clock.t += 0.2
    server.tick()
    assert gcs.take() == []                          # before the 250 ms item timeout: quiet
    re_requests = []
    for _ in range(5):
        clock.t += 0.26
        server.tick()
        re_requests += gcs.take()
    assert [(r.get_type(), r.seq) for r in re_requests] == [("MISSION_REQUEST_INT", 1)] * 5
    clock.t += 0.26
    server.tick()
    ack = gcs.one()
    assert ack.get_type() == "MISSION_ACK" and ack.type == MissionResult.OPERATION_CANCELLED
    assert server.items(0) == mission_local() and changes == [] and not server.busy
    clock.t += 10
    server.tick()
    assert gcs.take() == []


def test_re_request_resets_after_progress_and_duplicates_are_ignored(rig):
    server, gcs, clock, _ = rig
    items = mission_global()
    gcs.count(len(items))
    gcs.one()
    for i, it in enumerate(items):
        for _ in range(4):                           # 4 lost answers per item: never abandoned
            clock.t += 0.3
            server.tick()
            assert gcs.one().seq == i
        gcs.item(it)
        gcs.item(it)                                 # the answer to a re-request, arriving late
        r = gcs.take()
        if i < len(items) - 1:
            assert [(m.get_type(), m.seq) for m in r] == [("MISSION_REQUEST_INT", i + 1)]
    # the late duplicate of the last item is taken for a lost ACK and ACKed again
    assert [(m.get_type(), m.type) for m in r] == [("MISSION_ACK", MissionResult.ACCEPTED)] * 2
    assert server.items(0) == items


def test_lost_final_ack_duplicate_last_item_is_re_acked(rig):
    server, gcs, _, changes = rig
    items = mission_local()
    assert gcs.upload(items).type == MissionResult.ACCEPTED
    gcs.item(items[-1])
    ack = gcs.one()
    assert ack.type == MissionResult.ACCEPTED and server.items(0) == items and changes == [0]


def test_download_reads_a_snapshot_while_another_partner_uploads(rig):
    server, gcs, clock, _ = rig
    other = Wire(server, src=OTHER)
    stored(rig, mission_global())
    gcs.send(mav.MAVLink_mission_request_list_message(1, 1, 0))
    assert gcs.one().count == 6
    assert other.upload(mission_local()).type == MissionResult.ACCEPTED   # downloads never block uploads
    got = []
    for seq in range(6):
        gcs.send(mav.MAVLink_mission_request_int_message(1, 1, seq, 0))
        got.append(item_from_message(gcs.one()))
    assert got == [it.with_seq(it.seq, current=int(it.seq == 0)) for it in mission_global()]
    # an abandoned download's snapshot is dropped after download_timeout: requests read the store
    gcs.send(mav.MAVLink_mission_request_list_message(1, 1, 0))
    gcs.one()
    clock.t += 5.1
    server.tick()
    assert not server.busy
    gcs.send(mav.MAVLink_mission_request_int_message(1, 1, 1, 0))
    assert item_from_message(gcs.one()) == mission_local()[1]


def test_float_request_nacked_flips_to_int(rig):
    """MAVSDK NACKs the float MISSION_REQUEST with UNSUPPORTED: ask again with MISSION_REQUEST_INT."""
    server, gcs, _, _ = rig
    items = mission_local()
    gcs.count(len(items))
    gcs.one()
    gcs.item(items[0], int_variant=False)            # a float item: the server now asks in float
    assert gcs.one().get_type() == "MISSION_REQUEST"
    gcs.send(mav.MAVLink_mission_ack_message(1, 1, MissionResult.UNSUPPORTED, 0))
    r = gcs.one()
    assert (r.get_type(), r.seq) == ("MISSION_REQUEST_INT", 1)
    for it in items[1:]:
        gcs.item(it)
        r = gcs.one()
    assert r.type == MissionResult.ACCEPTED and server.items(0) == items


def test_rejection_explained_in_statustext(rig):
    server, gcs, _, _ = rig
    gcs.count(1)
    gcs.one()
    gcs.item(bad_item(0, command=31000))
    texts = [t.text for t in gcs.take("STATUSTEXT")]
    assert texts and "31000" in texts[0]


def test_mission_current_message(rig):
    server, gcs, _, _ = rig
    m = server.mission_current_message()
    assert m.total == 65535 and m.mission_state == mav.MISSION_STATE_NO_MISSION
    stored(rig, mission_global())
    m = server.mission_current_message(mission_state=mav.MISSION_STATE_ACTIVE, mission_mode=1)
    assert (m.seq, m.total, m.mission_state, m.mission_mode) == (0, 6, 3, 1)


def test_unexpected_failure_is_refused_not_raised(rig, monkeypatch):
    """Whatever goes wrong inside, the vehicle answers ERROR and keeps the stored mission."""
    import sitl.mission_protocol as mp
    server, gcs, _, changes = rig
    stored(rig, mission_global())
    gcs.count(1)
    gcs.one()
    monkeypatch.setattr(mp, "check_item", lambda *a: 1 / 0)
    gcs.item(bad_item(0, current=1))
    got = gcs.take("")
    assert [g.get_type() for g in got] == ["STATUSTEXT", "MISSION_ACK"] and "ZeroDivisionError" in got[0].text
    assert got[1].type == MissionResult.ERROR
    assert server.items(0) == mission_global() and not server.busy and changes == []


def test_random_messages_never_raise_nor_corrupt_the_store(rig):
    """Seeded fuzz: random mission messages with random fields, from two partners, with time
    passing. The stored lists change only together with an ACCEPTED MISSION_ACK and always pass
    the vehicle's own checks."""
    import random
    from models.mission import check_items
    server, gcs, clock, _ = rig
    other = Wire(server, src=OTHER)
    rnd = random.Random(7)
    good = mission_global()

    def rnd_item(seq):
        it = rnd.choice(good + fence() + rally())
        if rnd.random() < 0.3:
            it = MissionItem(**{**it.__dict__, rnd.choice(["frame", "command", "autocontinue"]): rnd.randint(0, 255)})
        if rnd.random() < 0.3:
            it = MissionItem(**{**it.__dict__, rnd.choice(["param1", "param2", "z"]): rnd.choice([math.nan, -1e9, 1e9, -1.0])})
        return it.with_seq(seq)
    makers = [
        lambda: mav.MAVLink_mission_count_message(1, 1, rnd.choice([0, 1, 2, 3, 6, 600]), rnd.choice([0, 1, 2, 5])),
        lambda: item_to_message(rnd_item(rnd.randint(0, 6)), 1, 1, int_variant=rnd.random() < 0.7),
        lambda: mav.MAVLink_mission_request_list_message(1, 1, rnd.choice([0, 1, 2, 9])),
        lambda: mav.MAVLink_mission_request_int_message(1, 1, rnd.randint(0, 8), rnd.choice([0, 1, 2])),
        lambda: mav.MAVLink_mission_request_message(1, 1, rnd.randint(0, 8), 0),
        lambda: mav.MAVLink_mission_clear_all_message(1, 1, rnd.choice([0, 1, 2, 255, 7])),
        lambda: mav.MAVLink_mission_ack_message(1, 1, rnd.choice([0, 3, 15]), rnd.choice([0, 1])),
        lambda: mav.MAVLink_mission_set_current_message(1, 1, rnd.randint(0, 9)),
    ]
    accepted = 0
    for _ in range(2000):
        before = {t: server.items(t) for t in (0, 1, 2)}
        w = gcs if rnd.random() < 0.8 else other
        assert w.send(rnd.choice(makers)()) is True
        if rnd.random() < 0.2:
            clock.t += rnd.choice([0.1, 0.3, 6.0])
            server.tick()
        replies = gcs.take() + other.take()
        ok = any(r.get_type() == "MISSION_ACK" and r.type == MissionResult.ACCEPTED for r in replies)
        accepted += ok
        for t in (0, 1, 2):
            now = server.items(t)
            assert now == before[t] or ok, (t, before[t], now)
            assert check_items(now, t) is None
    assert accepted > 10          # the fuzz did reach commits, not only rejections


# --- plan ids (MISSION_CURRENT.mission_id, as PX4) and progress in OFFBOARD ----------------------

def test_plan_id_is_px4s_crc32_of_the_items():
    """CRC32 as MAVLink FTP / PX4's crc32part (zlib's CRC without the inversions) over each item's
    packed (frame u8, command u16, autocontinue u8, param1..4 f32, x, y int32, z f32)."""
    import struct
    import zlib

    from models.mavlink_ext import crc32_part, plan_id
    data = bytes(range(256)) * 3
    assert crc32_part(data, 0xFFFFFFFF) ^ 0xFFFFFFFF == zlib.crc32(data)
    it = global_item(0, Cmd.NAV_WAYPOINT, 47.3980, 8.5460, 12.5, params=(1.0, 0.5, 0.0, math.nan))
    raw = struct.pack("<BHBffffiif", it.frame, it.command, it.autocontinue, *it.params, it.x, it.y, it.z)
    assert plan_id([it]) == crc32_part(raw) != 0
    items = mission_global()
    assert plan_id([]) == 0
    assert plan_id(items) == plan_id([i.with_seq(i.seq, current=0) for i in items])      # not seq/current
    moved = items[:1] + [global_item(1, Cmd.NAV_WAYPOINT, 47.3980, 8.5460, 12.6, params=(1.0, 0.5, 0.0, math.nan))] \
        + items[2:]
    assert plan_id(moved) != plan_id(items) and plan_id(items[:-1]) != plan_id(items)
    local = mission_local()                    # local x, y as MISSION_ITEM_INT carries them (m * 1e4)
    assert plan_id(local) != plan_id([local[0]]) and plan_id(local) == plan_id(list(local))


def test_mission_current_announces_the_plan_ids(rig):
    """MISSION_CURRENT carries mission_id / fence_id / rally_points_id (MAVLink 2 extensions) = the
    stored plans' ids; a decoder without the extension still reads the base fields."""
    from models.mavlink_ext import MAVLink as ExtMAVLink, plan_id
    server, gcs, _, _ = rig
    tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)

    def wire(m, ext=True):
        return (ExtMAVLink(None) if ext else mav.MAVLink(None)).decode(bytearray(m.pack(tx)))

    m = wire(server.mission_current_message())
    assert (m.mission_id, m.fence_id, m.rally_points_id, m.total) == (0, 0, 0, 65535)
    stored(rig, mission_global())
    stored(rig, fence(), 1)
    m = wire(server.mission_current_message())
    assert m.mission_id == plan_id(mission_global()) == server.plan_id(0) and m.total == 6
    assert m.fence_id == plan_id(fence()) != 0 and m.rally_points_id == 0
    old = wire(server.mission_current_message(), ext=False)
    assert (old.seq, old.total) == (0, 6) and not hasattr(old, "mission_id")
    stored(rig, mission_local())
    assert wire(server.mission_current_message()).mission_id == plan_id(mission_local())
    gcs.send(mav.MAVLink_mission_clear_all_message(1, 1, 255))
    m = wire(server.mission_current_message())
    assert (m.mission_id, m.fence_id) == (0, 0)


def test_a_rejected_upload_keeps_the_plan_id(rig):
    server, gcs, _, _ = rig
    stored(rig, mission_global())
    before = server.plan_id(0)
    gcs.count(2)
    gcs.one()
    gcs.item(bad_item(0, command=31000))
    assert server.plan_id(0) == before


class _Flight:
    """What sitl.mission_progress reads of the commander."""

    def __init__(self):
        from models import px4
        self.mode, self.armed, self.landed, self.took_off, self.t_us = px4.HOLD, True, False, True, 0
        self.meas = None
        self.events = []

    def at(self, p, mode=None, dt_us=10_000):
        import types
        self.meas = types.SimpleNamespace(p=list(p))
        self.mode = mode or self.mode
        self.t_us += dt_us

    def event(self, severity, text):
        self.events.append(text)


def test_progress_in_offboard_follows_the_vehicle(rig):
    """In OFFBOARD the vehicle reports items reached as the companion flies past them: take-off by
    altitude, DO_CHANGE_SPEED at once, waypoints within the acceptance radius after their hold
    time, the landing once landed; then the mission is complete. MISSION mode hands it back."""
    from models import px4
    from models.mission import Home, enu_item
    from sitl.mission_progress import MissionProgress
    from sitl.parameters import ParameterStore
    server, _, _, _ = rig
    home = Home(47.397742, 8.545594, 488.0)
    G = Frame.GLOBAL_RELATIVE_ALT
    items = [enu_item(0, Cmd.NAV_TAKEOFF, (0, 0, 2), frame=G, home=home),
             MissionItem(1, Frame.MISSION, Cmd.DO_CHANGE_SPEED, 0, 1, 1.0, 2.0, -1.0, 0.0),
             enu_item(2, Cmd.NAV_WAYPOINT, (10, 0, 2), frame=G, home=home, params=(1.0, 0.5, 0.0)),  # hold 1 s, r 0.5
             enu_item(3, Cmd.NAV_WAYPOINT, (10, 10, 2), frame=G, home=home),                       # NAV_ACC_RAD 2 m
             enu_item(4, Cmd.NAV_LAND, (10, 10, 0), frame=G, home=home)]
    stored(rig, items)
    store = ParameterStore()
    prog, f = MissionProgress(server, home, store), _Flight()
    f.at((0, 0, 2.0))
    prog.update(f)
    assert prog.mission_state() is None and prog.reached == []        # HOLD: nothing to report
    f.at((0, 0, 2.0), px4.OFFBOARD)
    prog.update(f)                                                     # the take-off (one position a tick)
    assert prog.reached == [0] and server.current_seq == 1
    f.at((0, 0, 2.0))
    prog.update(f)                                                     # the speed change
    assert prog.reached == [0, 1] and server.current_seq == 2
    assert prog.mission_state() == (mav.MISSION_STATE_ACTIVE, 2)
    f.at((9.0, 0, 2.0))
    prog.update(f)
    f.at((9.7, 0, 2.0))                                                # inside 0.5 m: the hold starts
    prog.update(f)
    f.at((9.8, 0, 2.0), dt_us=900_000)
    prog.update(f)
    assert prog.reached == [0, 1] and server.current_seq == 2          # 0.9 s of the 1 s hold
    f.at((9.9, 0, 2.0), dt_us=200_000)
    prog.update(f)
    assert prog.reached == [0, 1, 2] and server.current_seq == 3
    f.at((10, 8.5, 2.0))
    prog.update(f)                                                     # 1.5 m < NAV_ACC_RAD
    assert prog.reached == [0, 1, 2, 3] and server.current_seq == 4
    f.at((10, 10, 0.5), px4.LAND)
    prog.update(f)
    assert server.current_seq == 4 and not prog.complete               # still descending
    f.landed = True
    prog.update(f)
    assert prog.reached == [0, 1, 2, 3, 4] and prog.complete
    assert prog.mission_state() == (mav.MISSION_STATE_COMPLETE, 2) and f.events
    f.armed = False
    prog.update(f)
    assert prog.mission_state() == (mav.MISSION_STATE_COMPLETE, 2)     # complete stays complete
    f.armed, f.landed = True, False
    f.at((0, 0, 2.0), px4.MISSION)
    prog.update(f)
    assert prog.mission_state() is None                                # the navigator's from here


def test_progress_restarts_from_item_0_and_stops_when_abandoned(rig):
    from models import px4
    from models.mission import Home, enu_item
    from sitl.mission_progress import MissionProgress
    from sitl.parameters import ParameterStore
    server, _, _, _ = rig
    home = Home(47.397742, 8.545594, 488.0)
    items = [enu_item(i, Cmd.NAV_WAYPOINT, (5 * i, 0, 2), frame=Frame.GLOBAL_RELATIVE_ALT, home=home) for i in range(3)]
    stored(rig, items)
    server.set_current(2)
    prog, f = MissionProgress(server, home, ParameterStore()), _Flight()
    f.at((0, 0, 2), px4.OFFBOARD)
    prog.update(f)
    assert prog.reached == [0] and server.current_seq == 1              # from item 0, not the old current
    f.armed = False                                                     # disarmed before the end
    f.at((0, 0, 0))
    prog.update(f)
    assert prog.mission_state() is None
    prog.reached.clear()
    f.armed = True
    f.at((5, 0, 2), px4.HOLD)
    prog.update(f)
    assert prog.reached == []                                           # not flying the mission


def test_a_download_returns_the_uploaded_items_as_sent(rig):
    """What the offboard process flies without downloading after an upload whose plan the vehicle
    announces (offboard.session.Session.stored_as_uploaded): offboard.mission_client.as_sent of
    the items, with the current item the vehicle names, must be the download, field for field
    (values that float32 and degE7 cannot carry exactly, local and global items)."""
    from dataclasses import replace

    from models.mavlink_ext import plan_id
    from offboard.mission_client import as_sent
    server, gcs, _, _ = rig
    for make in (mission_global, mission_local):
        items = [replace(it, param2=0.231 + it.seq / 3, z=it.z + 1 / 3) for it in make()]
        assert gcs.upload(items).type == MissionResult.ACCEPTED
        sent = [replace(it, current=int(it.seq == server.current_seq)) for it in as_sent(items)]
        got = gcs.download()
        assert got == sent and [repr(a) for a in got] == [repr(b) for b in sent]   # every field, NaN too
        assert plan_id(sent) == plan_id(got)
