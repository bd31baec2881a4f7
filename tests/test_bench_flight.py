"""`quadgp bench flight --json`: the shape of its report (one real lockstep flight), not its speed."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_flight_json_shape(tmp_path):
    # the reference worker forced on (offboard.references.worker_pays: a busy machine would not start it)
    env = dict(os.environ, MAVLINK20="1", PYTHONPATH=str(REPO), QUADGP_REFERENCE_WORKER="1")
    p = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "flight", "--json", "--repeats", "1",
                        "--out", str(tmp_path)], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    r = json.loads(p.stdout)
    assert r["target"] == "flight" and r["repeats"] == 1 and len(r["runs"]) == 1
    run = r["runs"][0]
    # the flight is the lemniscate of `quadgp fly`, landed: about 29 s simulated at 100 Hz ticks
    assert 20.0 < r["sim_time_s"] < 60.0 and run["per_tick_ms"]["ticks"] == round(r["sim_time_s"] * 100)
    assert r["rms_error"] < 0.1
    assert set(run["cpu_s"]) == {"sitl", "offboard", "sitl_flight", "offboard_flight", "offboard_reference_worker"}
    assert all(v > 0 for v in run["cpu_s"].values())    # the reference worker built the mission's reference
    assert run["cpu_s"]["sitl_flight"] < run["cpu_s"]["sitl"] and run["cpu_s"]["offboard_flight"] < run["cpu_s"]["offboard"]
    assert set(run["sitl_s"]) == {"physics", "vehicle", "telemetry", "truth_log", "serve", "send", "wait_other"}
    assert set(run["offboard_s"]) == {"decode", "wait", "estimator", "mission", "busy", "send", "control_step", "untimed",
                                      "mpc_build", "prepare"}
    assert all(v >= 0.0 for v in [*run["sitl_s"].values(), *run["offboard_s"].values()])
    w = run["wall_s"]
    # consistency of the clocks, not speed: stages fit in the flight phase, the phase in the command
    assert sum(run["sitl_s"].values()) <= w["command"] and w["flight_phase"] <= w["command"]
    assert 0.0 < w["start_up_turn"] < w["flight_phase"]
    # the factors are printed to 0.01 (half of that is rounding, whatever the factor: a loaded
    # machine's 0.28x failed a purely relative 1 %)
    assert abs(r["realtime_factor"] - r["sim_time_s"] / w["flight_phase"]) < 0.01 * r["realtime_factor"] + 0.005
    assert abs(r["realtime_factor_command"] - r["sim_time_s"] / w["command"]) < 0.01 * r["realtime_factor_command"] + 0.005
    assert (tmp_path / "run0" / "truth.npz").is_file()
    # both logs record the code that flew, this tree's (models.codeid): runs of a tree that changed
    # between them are reported as such, not as a non-determinism
    from models.codeid import digest_of
    assert run["code"] == {"offboard": digest_of(REPO), "sitl": digest_of(REPO)} and r["code"] == [run["code"]]
    # the SITL says which native step it ran: the compiled one wherever gcc is (docs/sitl-physics.md)
    sitl_log = (tmp_path / "run0" / "sitl.log").read_text()
    assert "(native, compiled step)" in sitl_log or (shutil.which("gcc") is None and "(native, python step)" in sitl_log)


def test_bench_flight_rejects_bad_repeats():
    env = dict(os.environ, MAVLINK20="1", PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "flight", "--repeats", "0"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "--repeats must be >= 1" in p.stderr
