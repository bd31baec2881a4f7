"""`quadgp plot flight LOG [--truth TRUTH] -o FILE.png`: top view of a flight and its error over time.

Left: the reference and the flown path seen from above (the SITL's ground truth when given, else
the offboard estimate). Right: the Euclidean position error over simulated time, the tracking
window (the mission reference, docs/logs.md) shaded.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

DESCRIPTION = "Plot a flight log: top view of reference and flown path, position error over time."


def configure(p) -> None:
    p.add_argument("log", help="flight log (.npz) of `quadgp offboard` / `quadgp fly`")
    p.add_argument("--truth", metavar="FILE.npz", default=None,
                   help="the SITL's truth log of the same flight (default: the estimate is plotted)")
    p.add_argument("-o", "--output", default="flight.png", help="figure file (PNG/PDF/SVG)")


def plot_flight(log_path, truth_path, out) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from offboard.flightlog import load_flight_log
    from sitl.truth_log import load_truth_log
    f = load_flight_log(log_path)
    t, ref = f["t"], f["x_ref"][:, 0:3]
    flown, label = f["x_est"][:, 0:3], "estimate"
    if truth_path is not None:
        truth = load_truth_log(truth_path)
        tt, xt = truth["t"], truth["x"]
        i = np.clip(np.searchsorted(tt, t), 0, len(tt) - 1)
        flown, label = xt[i, 0:3], "flown (truth)"
    meta = f["meta"]
    err = np.linalg.norm(flown - ref, axis=1)
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5))
    fly = f["phase"] >= 1
    a1.plot(ref[fly, 0], ref[fly, 1], "k--", lw=1.0, label="reference")
    a1.plot(flown[fly, 0], flown[fly, 1], "C1", lw=1.2, label=label)
    a1.set_xlabel("east [m]")
    a1.set_ylabel("north [m]")
    a1.set_aspect("equal", adjustable="datalim")
    a1.legend(loc="best")
    a1.set_title(f"{meta.get('ref_name', 'flight')} - {meta.get('controller')}")
    a2.plot(t, err * 1e3, "C0", lw=1.0)
    if meta.get("ref_t0") is not None:
        t0, t1 = meta["ref_t0"], meta["ref_t0"] + meta["ref_duration"]
        a2.axvspan(t0, t1, color="0.9", label="tracking window")
        w = (t >= t0) & (t <= t1)
        if w.any():
            rms = float(np.sqrt(np.mean(err[w] ** 2)))
            a2.set_title(f"position error: RMS {rms * 1e3:.1f} mm in the window")
        a2.legend(loc="upper left")
    a2.set_xlabel("simulated time [s]")
    a2.set_ylabel("position error [mm]")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run(args) -> int:
    from offboard.flightlog import FlightLogError
    try:
        out = plot_flight(args.log, args.truth, args.output)
    except (FlightLogError, OSError, KeyError, ValueError) as exc:
        print(f"quadgp plot flight: {exc}")
        return 1
    print(f"wrote {out}")
    return 0
