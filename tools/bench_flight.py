"""`quadgp bench flight`: one lockstep process flight of the lemniscate, and where its wall time goes.

The flight is `quadgp fly`'s (tools.fly_cmd: SITL + offboard processes over UDP, lockstep), so its
numbers are the ones a researcher waits for. Both processes keep cumulative stage timers
(time.perf_counter sums, always on): the SITL's in its exit line ``sitl: timing {json}`` (physics,
vehicle logic, telemetry snapshot + encode, truth log, serving the links, sending, the rest: waiting),
the offboard's in its JSON summary (``timing``: decode, wait, estimator, mission transfer, busy
(waiting for background work: the MPC build's rest, the references), sends, control steps, the
flight's untimed rest, MPC build, gp-ref preparation). This command adds the launcher's view: the offboard process's start-up until
it listens (interpreter, imports, settings, GP model), the whole command, and the real-time factors

    realtime_factor          simulated time / wall time of the flight phase (SITL's first to last tick)
    realtime_factor_command  simulated time / wall time of the whole flight command (start to stop)
    wall_s.start_up_turn     of the flight phase, the longest wall wait between two SITL ticks: the
                             offboard's start-up turn (MPC build's rest, mission transfer, reference)

With --repeats N the flight is flown N times (same seed: the same flight; ``deterministic`` says whether
it was, ``lockstep_fallbacks`` counts real-time fallbacks of a starved process, which break that)
and the medians are reported with each run's numbers. Wall times share the machine with whatever
else runs: the load average is reported with them (docs/performance.md).
"""
from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from pathlib import Path


def fly_once(out: Path, max_speed: float, seed: int, controller: str) -> dict:
    """One flight; its timings (wall s) and what identifies it (rms error, simulated time)."""
    from tools.evaluation import evaluate_flight, read_offboard_summary
    from tools.fly_cmd import FlightSetup, open_flight

    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    pair, _choice = open_flight(FlightSetup(out=out, max_speed=max_speed, seed=seed, controller=controller))
    with pair:
        pair.start()
        t_ready = time.perf_counter()
        code = pair.wait(600.0)
    t_end = time.perf_counter()
    if code != 0:
        raise RuntimeError(f"the benchmark flight failed (offboard exit {code}); see {pair.paths.offboard_log}")
    sitl = _sitl_timing(pair.paths.sitl_log)
    off = read_offboard_summary(pair.paths.offboard_out).get("timing")
    if sitl is None or off is None:
        raise RuntimeError("a process wrote no stage timers (timing): is this tree's sitl/offboard on PYTHONPATH?")
    flown = evaluate_flight(pair.paths.log, pair.paths.truth, pair.paths.offboard_out)
    rms, fallbacks = flown.summary()["rms_error"], flown.lockstep_fallbacks
    sim_t = sitl["sim_time_s"]
    command = t_end - t0
    flight = sitl["flight_wall_s"]
    return {
        "rms_error": rms, "lockstep_fallbacks": fallbacks, "code": flown.code, "sim_time_s": sim_t, "load_average_1min": round(load0, 2),
        "realtime_factor": round(sim_t / flight, 2), "realtime_factor_command": round(sim_t / command, 2),
        "wall_s": {"command": round(command, 3), "offboard_start_and_imports": round(t_ready - t0, 3),
                   "flight_phase": round(flight, 3),
                   # of the flight phase: the longest wait between two SITL ticks, the offboard's
                   # start-up turn (the rest of the MPC build, mission transfer, reference)
                   "start_up_turn": round(sitl["longest_gap_s"], 3)},
        "sitl_s": {k: sitl[k] for k in ("physics", "vehicle", "telemetry", "truth_log", "serve", "send", "wait_other")},
        "offboard_s": {k: v for k, v in off.items()
                       if k not in ("process_cpu", "flight_cpu", "flight_wall", "reference_worker_cpu")},
        # CPU seconds of each whole process (start-up included) and of its flight phase (the SITL's
        # first to last tick; the offboard's first tick to its summary): robust on a shared
        # machine, where wall time also counts the other processes' turns
        "cpu_s": {"sitl": sitl["process_cpu_s"], "offboard": off["process_cpu"],
                  "sitl_flight": sitl["flight_cpu_s"], "offboard_flight": off["flight_cpu"],
                  # the offboard's reference worker (offboard.reference.worker: scipy's import and the
                  # mission reference, on the other core), whole process
                  "offboard_reference_worker": off.get("reference_worker_cpu", 0.0)},
        "per_tick_ms": {
            "ticks": sitl["ticks"],
            "sitl_physics": round(1e3 * sitl["physics"] / sitl["ticks"], 4),
            "sitl_telemetry_encode": round(1e3 * sitl["telemetry"] / sitl["ticks"], 4),
            "sitl_send": round(1e3 * sitl["send"] / sitl["ticks"], 4),
            "offboard_decode": round(1e3 * off["decode"] / sitl["ticks"], 4),
            "offboard_estimator": round(1e3 * off["estimator"] / sitl["ticks"], 4),
        },
    }


def _sitl_timing(path: Path) -> dict | None:
    """The SITL's stage timers: the JSON of its last ``sitl: timing`` line on stderr."""
    lines = [ln for ln in Path(path).read_text(errors="replace").splitlines() if ln.startswith("sitl: timing {")]
    return json.loads(lines[-1][len("sitl: timing "):]) if lines else None


def _median_of(runs: list[dict], *keys) -> float:
    vals = []
    for r in runs:
        v = r
        for k in keys:
            v = v[k]
        vals.append(v)
    return round(statistics.median(vals), 4)


def bench_flight(repeats: int = 1, max_speed: float = 8.0, seed: int = 0, controller: str = "auto",
                 out: str | None = None) -> dict:
    runs = []
    with tempfile.TemporaryDirectory(prefix="quadgp-bench-flight-") as tmp:
        base = Path(out) if out else Path(tmp)
        for i in range(repeats):
            runs.append(fly_once(base / f"run{i}", max_speed, seed, controller))
    # the same seed must give the same flight; a lockstep fallback to real time (a process starved
    # for --lockstep-timeout wall seconds on an overloaded machine) breaks that, and is reported
    # (and only flights of the same code can be: a tree that changed between runs says so here)
    deterministic = len({r["rms_error"] for r in runs}) == 1
    codes = sorted({json.dumps(r["code"], sort_keys=True) for r in runs})
    med = {"realtime_factor": _median_of(runs, "realtime_factor"),
           "realtime_factor_command": _median_of(runs, "realtime_factor_command")}
    for group in ("wall_s", "cpu_s", "sitl_s", "offboard_s", "per_tick_ms"):
        med[group] = {k: _median_of(runs, group, k) for k in runs[0][group]}
    return {"target": "flight", "mission": f"lemniscate {max_speed:g} m/s", "seed": seed, "repeats": repeats,
            "deterministic": deterministic, "lockstep_fallbacks": sum(r["lockstep_fallbacks"] for r in runs),
            "code": [json.loads(c) for c in codes],
            "rms_error": runs[0]["rms_error"], "sim_time_s": runs[0]["sim_time_s"],
            "realtime_factor": med["realtime_factor"], "realtime_factor_command": med["realtime_factor_command"],
            "median": med, "runs": runs}


def print_table(r: dict) -> None:
    m = r["median"]
    print(f"bench flight: {r['mission']}, seed {r['seed']}, {r['repeats']} run(s), {r['sim_time_s']:.2f} s simulated, "
          f"rms error {r['rms_error']:.17g} m")
    if not r["deterministic"] or r["lockstep_fallbacks"]:
        print(f"WARNING: {r['lockstep_fallbacks']} lockstep fallback(s) to real time (a process starved on a loaded "
              f"machine); rms errors {[x['rms_error'] for x in r['runs']]}: not the deterministic flight")
    if len(r["code"]) > 1 or any(c["offboard"] != c["sitl"] for c in r["code"]):
        print(f"WARNING: the processes flew different code (models.codeid digests {r['code']}): the tree changed "
              "between or during the runs, so they are not the same flight")
    print(f"real-time factor: flight phase {r['realtime_factor']:.2f}x, whole command {r['realtime_factor_command']:.2f}x "
          f"(medians; load averages {[x['load_average_1min'] for x in r['runs']]})")
    for group, title in (("wall_s", "wall (s)"), ("cpu_s", "process CPU (s)"), ("sitl_s", "SITL stages (s)"), ("offboard_s", "offboard stages (s)"),
                         ("per_tick_ms", "per tick (ms)")):
        print(f"{title:<22}" + ", ".join(f"{k} {v:g}" for k, v in m[group].items()))


def run(args) -> int:
    import sys
    if args.repeats < 1:
        print("error: --repeats must be >= 1", file=sys.stderr)
        return 2
    try:
        from tools.fly_cmd import FlyError
        from tools.processes import ProcessError
        result = bench_flight(args.repeats, args.max_speed, args.seed, "auto", args.out)
    except (RuntimeError, ProcessError, FlyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    from tools.report import machine
    result["machine"] = machine()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result)
    return 0
