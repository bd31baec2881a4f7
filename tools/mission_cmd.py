"""`quadgp mission ACTION ...`: a small ground station for missions over the GCS link.

  quadgp mission upload FILE          upload a .waypoints/.txt (QGC WPL 110) or .plan file
  quadgp mission download -o FILE     save the vehicle's mission (a .plan also gets fence and rally)
  quadgp mission clear                clear the vehicle's mission (--type fence|rally|all)
  quadgp mission check FILE           validate a file offline, as the vehicle would

Add an action by adding a line to ACTIONS: name -> (module, help). A module other than this one
provides ``configure(parser)`` and ``run(args) -> int``, as the top-level subcommands do; the
actions of this module are its ``configure_<name>`` / ``run_<name>`` functions.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import time

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink's mavutil is imported (in run only)

DESCRIPTION = ("Missions over MAVLink: upload, download and clear the vehicle's mission, fence and rally "
               "points (QGC WPL 110 .waypoints/.txt and QGC .plan files).")

# name -> (module, one-line help)
ACTIONS: dict[str, tuple[str, str]] = {
    "upload": (__name__, "upload a mission file (.waypoints/.txt QGC WPL 110, or .plan) to the vehicle"),
    "download": (__name__, "download the vehicle's mission to a file (-o FILE.waypoints|.plan)"),
    "clear": (__name__, "clear the vehicle's mission (or fence, rally, all)"),
    "check": (__name__, "check a mission file offline with the vehicle's rules (no connection)"),
    "lemniscate": ("tools.missions", "write the paper's lemniscate as a mission file (-o FILE.waypoints|.plan)"),
}

TYPES = {"mission": 0, "fence": 1, "rally": 2, "all": 255}
DEFAULT_CONNECT = "udpin:127.0.0.1:14550"


def configure(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, (module, help_text) in ACTIONS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text,
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        mod = sys.modules[__name__] if module == __name__ else importlib.import_module(module)
        if module == __name__:
            getattr(mod, f"configure_{name}")(sp)
            sp.set_defaults(_action=getattr(mod, f"run_{name}"))
        else:
            mod.configure(sp)
            sp.set_defaults(_action=mod.run)


def run(args: argparse.Namespace) -> int:
    return int(args._action(args) or 0)


# --- options ----------------------------------------------------------------------------------

def _link_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", default=DEFAULT_CONNECT,
                   help="pymavlink connection string of the GCS link (the SITL sends to 127.0.0.1:14550)")
    p.add_argument("--sysid", type=int, default=1, help="target vehicle system id")
    p.add_argument("--compid", type=int, default=1, help="target vehicle component id")
    p.add_argument("--source-system", type=int, default=255, help="our system id (a GCS)")
    p.add_argument("--heartbeat-timeout", type=float, default=10.0, help="s to wait for the vehicle's heartbeat")
    p.add_argument("--timeout", type=float, default=1.0, help="s per protocol step before re-sending")
    p.add_argument("--retries", type=int, default=5, help="re-sends per protocol step")


def _type_option(p: argparse.ArgumentParser, default: str, choices=("mission", "fence", "rally", "all")) -> None:
    p.add_argument("--type", dest="mission_type", default=default, choices=choices,
                   help="which list: auto = what the file type holds (.plan: mission + fence + rally)")


def _line0_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--wpl-line0", default="auto", choices=("auto", "home", "item"),
                   help="QGC WPL files: auto = line 0 is the planned home (not uploaded) when it is a NAV_WAYPOINT in "
                        "frame 0 with current=1, as QGC and Mission Planner write it; home = always; item = never "
                        "(upload every line, as MAVProxy's `wp load` does)")


def configure_upload(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="mission file: .waypoints / .txt (QGC WPL 110) or .plan (QGC)")
    _type_option(p, "auto", ("auto", "mission", "fence", "rally"))
    _line0_option(p)
    _link_options(p)


def configure_download(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", required=True, help="file to write: .waypoints / .txt or .plan")
    _type_option(p, "auto", ("auto", "mission", "fence", "rally"))
    p.add_argument("--home", type=float, nargs=3, metavar=("LAT", "LON", "ALT"),
                   help="planned home (deg, deg, m AMSL): the .plan's plannedHomePosition (default: the vehicle's "
                        "HOME_POSITION, else the first global waypoint); for a WPL file a home line 0 as QGC and "
                        "Mission Planner write it (default: none, every line an item as MAVProxy's `wp save` writes)")
    _link_options(p)


def configure_clear(p: argparse.ArgumentParser) -> None:
    _type_option(p, "mission")
    _link_options(p)


def configure_check(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="mission file: .waypoints / .txt or .plan")
    _type_option(p, "auto", ("auto", "mission", "fence", "rally"))
    _line0_option(p)


# --- helpers ----------------------------------------------------------------------------------

def _err(text: str) -> None:
    print(f"quadgp mission: {text}", file=sys.stderr)


def _is_plan(path: str) -> bool:
    return path.lower().endswith(".plan")


def _lists_from_file(path: str, mission_type: str, wpl_line0: str = "auto"):
    """The item lists to upload or check, by type, and the file (raises MissionFileError)."""
    from models.mission import read_mission_doc
    if mission_type != "auto":
        t = TYPES[mission_type]
        doc = read_mission_doc(path, default_type=t, wpl_line0=wpl_line0)
        return {t: doc.lists.get(t, [])}, doc
    doc = read_mission_doc(path, wpl_line0=wpl_line0)
    # A .plan always carries geoFence/rallyPoints, usually empty: don't clear the vehicle's
    # fence just because the plan has none (ask for --type fence to do that).
    return {t: items for t, items in doc.lists.items() if t == 0 or items}, doc


class _Session:
    """An open GCS connection to one vehicle, printing the vehicle's STATUSTEXT as it comes."""

    def __init__(self, args: argparse.Namespace):
        from pymavlink import mavutil
        from offboard.mission_client import MissionClient
        self.texts: list[str] = []
        try:
            self.conn = mavutil.mavlink_connection(args.connect, source_system=args.source_system,
                                                   source_component=190)
        except OSError as e:
            raise ConnectionError(f"cannot open {args.connect}: {e} (is another ground station using the port?)") from e
        self._wait_heartbeat(args)
        self.client = MissionClient(self.conn, args.sysid, args.compid, timeout=args.timeout,
                                    retries=args.retries, on_message=self._other)

    def _wait_heartbeat(self, args) -> None:
        deadline = time.monotonic() + args.heartbeat_timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if m is not None and (m.get_srcSystem(), m.get_srcComponent()) == (args.sysid, args.compid):
                return
        self.conn.close()
        raise ConnectionError(f"no heartbeat from vehicle {args.sysid}/{args.compid} on {args.connect} within "
                              f"{args.heartbeat_timeout:g} s: is the SITL running (`quadgp sitl`), and is this "
                              "its GCS link? (--connect)")

    def _other(self, m) -> None:
        if m.get_type() == "STATUSTEXT":
            self.texts.append(m.text)

    def explain(self) -> None:
        for t in self.texts:
            _err(f"vehicle says: {t}")
        self.texts.clear()

    def close(self) -> None:
        self.conn.close()


def _with_session(args, body) -> int:
    from models.mission import MissionFileError
    from offboard.mission_client import MissionError
    try:
        session = _Session(args)
    except ConnectionError as e:
        _err(str(e))
        return 1
    try:
        return int(body(session) or 0)
    except MissionError as e:
        session.explain()
        _err(str(e))
        return 1
    except MissionFileError as e:
        _err(str(e))
        return 2
    finally:
        session.close()


_NAMES = {v: k for k, v in TYPES.items()}


# --- actions ----------------------------------------------------------------------------------

def run_upload(args: argparse.Namespace) -> int:
    from models.mission import MissionFileError, result_words
    try:
        lists, doc = _lists_from_file(args.file, args.mission_type, args.wpl_line0)
    except MissionFileError as e:
        _err(str(e))
        return 2
    for note in doc.notes:
        print(f"note: {note}")

    def body(s: _Session) -> int:
        for t, items in lists.items():
            result = s.client.upload(items, t)
            print(f"upload {_NAMES[t]}: {len(items)} items -> vehicle {args.sysid}/{args.compid}: {result_words(result)}")
        return 0
    return _with_session(args, body)


def run_download(args: argparse.Namespace) -> int:
    from models.mission import Home, MissionFileError, file_format, write_mission
    from pathlib import Path
    try:
        file_format(Path(args.output))
    except MissionFileError as e:
        _err(str(e))
        return 2
    if args.mission_type == "auto":
        types = [0, 1, 2] if _is_plan(args.output) else [0]
    else:
        types = [TYPES[args.mission_type]]

    def body(s: _Session) -> int:
        items = []
        for t in types:
            got = s.client.download(t)
            print(f"download {_NAMES[t]}: {len(got)} items from vehicle {args.sysid}/{args.compid}")
            items += got
        if args.home:
            home = Home(*args.home)
        else:   # a .plan needs its plannedHomePosition; a WPL file gets a home line only when asked
            home = _vehicle_home(s, args) if _is_plan(args.output) else None
        write_mission(args.output, items, home=home)
        print(f"wrote {args.output}")
        return 0
    return _with_session(args, body)


def _vehicle_home(s: _Session, args: argparse.Namespace, timeout: float = 2.0):
    """The vehicle's HOME_POSITION (asked for with REQUEST_MESSAGE), or None if it sends none."""
    from models.mission import Home
    from models.px4 import MSG_ID_HOME_POSITION, Cmd
    s.conn.mav.command_long_send(args.sysid, args.compid, Cmd.REQUEST_MESSAGE, 0, MSG_ID_HOME_POSITION,
                                 0, 0, 0, 0, 0, 0)
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        m = s.conn.recv_match(type="HOME_POSITION", blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == args.sysid:
            return Home(m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0)
    _err(f"the vehicle sent no HOME_POSITION within {timeout:g} s: the planned home is a guess (use --home)")
    return None


def run_clear(args: argparse.Namespace) -> int:
    from models.mission import result_words
    t = TYPES[args.mission_type]

    def body(s: _Session) -> int:
        result = s.client.clear(t)
        print(f"clear {args.mission_type} on vehicle {args.sysid}/{args.compid}: {result_words(result)}")
        return 0
    return _with_session(args, body)


def run_check(args: argparse.Namespace) -> int:
    from models.mission import MissionFileError, check_items, item_position_enu
    try:
        lists, doc = _lists_from_file(args.file, args.mission_type, args.wpl_line0)
    except MissionFileError as e:
        _err(str(e))
        return 2
    for note in doc.notes:
        print(f"note: {note}")
    if doc.home is not None:
        print(f"planned home: {doc.home.lat:.7f}, {doc.home.lon:.7f}, {doc.home.alt:g} m AMSL")
    ok = True
    for t, items in lists.items():
        bad = check_items(items, t)
        if bad is None and t == 0 and doc.home is not None:
            bad = _below_planned_home(items, doc.home, item_position_enu)
        print(f"{_NAMES[t]}: {len(items)} items: " + ("ok" if bad is None else f"would be rejected: {bad}"))
        ok = ok and bad is None
    return 0 if ok else 1


def _below_planned_home(items, home, item_position_enu) -> str | None:
    """AMSL items can only be checked against a home: the file's planned home."""
    from models.mission import AMSL_FRAMES, FLY_TO_CMDS
    from models.px4 import Cmd
    for it in items:
        if it.frame in AMSL_FRAMES and it.command in FLY_TO_CMDS and it.command != Cmd.NAV_LAND:
            up = item_position_enu(it, home)[2]
            if up < 0:
                return f"item {it.seq}: altitude {it.z:g} m AMSL is {-up:.1f} m below the planned home ({home.alt:g} m AMSL)"
    return None
