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


def configure_upload(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="mission file: .waypoints / .txt (QGC WPL 110) or .plan (QGC)")
    _type_option(p, "auto", ("auto", "mission", "fence", "rally"))
    _link_options(p)


def configure_download(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", required=True, help="file to write: .waypoints / .txt or .plan")
    _type_option(p, "auto", ("auto", "mission", "fence", "rally"))
    p.add_argument("--home", type=float, nargs=3, metavar=("LAT", "LON", "ALT"),
                   help="plannedHomePosition for a .plan (default: the first global waypoint)")
    _link_options(p)


def configure_clear(p: argparse.ArgumentParser) -> None:
    _type_option(p, "mission")
    _link_options(p)


def configure_check(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="mission file: .waypoints / .txt or .plan")
    _type_option(p, "auto", ("auto", "mission", "fence", "rally"))


# --- helpers ----------------------------------------------------------------------------------

def _err(text: str) -> None:
    print(f"quadgp mission: {text}", file=sys.stderr)


def _is_plan(path: str) -> bool:
    return path.lower().endswith(".plan")


def _lists_from_file(path: str, mission_type: str) -> dict[int, list]:
    """The item lists to upload or check, by type (raises MissionFileError)."""
    from models.mission import read_mission_file
    if mission_type != "auto":
        t = TYPES[mission_type]
        return {t: read_mission_file(path, default_type=t).get(t, [])}
    by_type = read_mission_file(path)
    # A .plan always carries geoFence/rallyPoints, usually empty: don't clear the vehicle's
    # fence just because the plan has none (ask for --type fence to do that).
    return {t: items for t, items in by_type.items() if t == 0 or items}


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
        lists = _lists_from_file(args.file, args.mission_type)
    except MissionFileError as e:
        _err(str(e))
        return 2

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
        home = Home(*args.home) if args.home else None
        write_mission(args.output, items, home=home)
        print(f"wrote {args.output}")
        return 0
    return _with_session(args, body)


def run_clear(args: argparse.Namespace) -> int:
    from models.mission import result_words
    t = TYPES[args.mission_type]

    def body(s: _Session) -> int:
        result = s.client.clear(t)
        print(f"clear {args.mission_type} on vehicle {args.sysid}/{args.compid}: {result_words(result)}")
        return 0
    return _with_session(args, body)


def run_check(args: argparse.Namespace) -> int:
    from models.mission import MissionFileError, check_items
    try:
        lists = _lists_from_file(args.file, args.mission_type)
    except MissionFileError as e:
        _err(str(e))
        return 2
    ok = True
    for t, items in lists.items():
        bad = check_items(items, t)
        print(f"{_NAMES[t]}: {len(items)} items: " + ("ok" if bad is None else f"would be rejected: {bad}"))
        ok = ok and bad is None
    return 0 if ok else 1
