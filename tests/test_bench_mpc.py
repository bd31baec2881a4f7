"""`quadgp bench mpc --json`: one run measures the three controllers on one reference (no speed asserted)."""
import json

from tools.cli import main


def test_bench_mpc_json(capsys):
    rc = main(["bench", "mpc", "--json", "--speed", "5", "--duration", "8", "--residual", "analytic", "--noise", "off",
               "--step", "both"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    names = [(c["controller"], c["step_route"]) for c in res["controllers"]]
    assert names == [(c, s) for s in ("compiled", "python") for c in ("nominal", "gp-full", "gp-ref")]
    assert set(res["ratios_by_step_route"]) == {"compiled", "python"}
    # the two step routes fly the same flights (the same commands to rounding): an A/B of time only
    for a, b in zip(res["controllers"][:3], res["controllers"][3:]):
        assert abs(a["rms_error_m"] - b["rms_error_m"]) < 1e-9
        # the same QPs, so the same ones on the QP's fast path (the shim is shared)
        assert (a["qp_fast_path_share"], a["ipm_solves"]) == (b["qp_fast_path_share"], b["ipm_solves"])
    for c in res["controllers"]:
        assert c["failures"] == 0 and c["route"] in ("gcc", "vm")
        assert c["qp_route"] in ("hpipm-direct", "casadi-conic")   # named, as the QP-data route is
        assert 0 < c["median_ms"] <= c["p95_ms"] <= c["max_ms"]
        assert c["steps"] == round(res["reference"]["duration_s"] * 50)
        # every QP either took the fast path or went to the IPM, which then iterated
        assert c["ipm_solves"] == round(c["steps"] * (1.0 - c["qp_fast_path_share"]))
        assert c["ipm_solves"] == 0 or c["ipm_iterations_mean"] >= 1
    assert res["gp_ref_precompute_ms"] > 0
    assert res["ratios"]["paper gp-ref/nominal"] == 3.452 / 1.489
    # the GP corrections help here too (drag law residual, 5 m/s): a behaviour, not a speed
    errs = {c["controller"]: c["rms_error_m"] for c in res["controllers"][:3]}
    assert errs["gp-ref"] < errs["nominal"] and errs["gp-full"] < errs["nominal"]


def test_bench_mpc_bad_args(capsys):
    assert main(["bench", "mpc", "--speed", "-1"]) == 2
    assert "positive" in capsys.readouterr().err
