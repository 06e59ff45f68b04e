"""Calibration: the eq (32) fit, load-cell gains, Experiment I on the simulated rig."""
import json

import numpy as np
import pytest

from palpation import config
from palpation.calibrate import (error_table, estimate_forces, fit_kinematics,
                                 simulate_experiment_one)
from palpation.factory import build_rig, robot_params
from tests.helpers import cli, one_line_error


def test_eq32_fit_recovers_known_correction(rng):
    kappa, theta_c = 1.169, 15.21
    actual = np.linspace(15, 90, 16)
    desired = kappa * actual - theta_c + rng.normal(0, 0.4, actual.shape)
    fit = fit_kinematics(desired, actual)
    assert abs(fit.kappa - kappa) < 3 * fit.kappa_se and fit.kappa_se < 0.01
    assert abs(fit.theta_c_deg - theta_c) < 3 * fit.theta_c_deg_se and fit.theta_c_deg_se < 0.8
    assert fit.rms_deg == pytest.approx(0.4, rel=0.5)
    exact = fit_kinematics(kappa * actual - theta_c, actual)
    assert exact.kappa == pytest.approx(kappa, abs=1e-12) and exact.theta_c_deg == pytest.approx(theta_c, abs=1e-10)


def test_calibrate_kinematics_cli(tmp_path, rng):
    actual = np.linspace(20, 85, 10)
    desired = 1.1 * actual - 9.0 + rng.normal(0, 0.2, 10)
    p = tmp_path / "k.csv"
    p.write_text("desired_deg,actual_deg\n" + "".join(f"{d},{a}\n" for d, a in zip(desired, actual)))
    r = cli("calibrate", "kinematics", p, "--json", "--plot", tmp_path / "fig10.png")
    d = json.loads(r.stdout)
    assert d["kappa"] == pytest.approx(1.1, abs=0.02) and d["theta_c_deg"] == pytest.approx(9.0, abs=1.0)
    assert (tmp_path / "fig10.png").exists()
    r = cli("calibrate", "kinematics", p)
    assert "[robot]\nkappa = " in r.stdout and "theta_c_deg = " in r.stdout
    # the printed lines load as a config
    snippet = r.stdout.split("Paste into your config:\n", 1)[1]
    cfg = config.parse(snippet)
    assert cfg.robot.kappa == pytest.approx(d["kappa"], abs=1e-4)


@pytest.mark.parametrize("body, needle", [
    ("desired,actual_deg\n1,2\n3,4\n5,6\n", "missing column(s) desired_deg"),
    ("desired_deg,actual_deg\n10,12\n20,abc\n30,33\n", "row 3, column actual_deg: 'abc' is not a number"),
    ("desired_deg,actual_deg\n10,12\n20,22\n", "2 data row(s); need at least 3"),
    ("desired_deg,actual_deg\n10,12\n20\n30,31\n", "row 3 has 1 fields"),
    ("", "empty file"),
])
def test_malformed_csv_exit_2_naming_file_and_row(tmp_path, body, needle):
    p = tmp_path / "bad.csv"
    p.write_text(body)
    line = one_line_error(cli("calibrate", "kinematics", p))
    assert str(p) in line and needle in line


def test_experiment_one_sim_errors_come_from_its_noise_alone(tmp_path):
    """What this can show: the protocol and the estimator add no error of their own — with
    the load cells' noise and friction off, the errors are the 12-bit quantisation's
    (hundredths of a gram); with them on (set to the paper's resolution, 2 g and 5 g),
    the errors are the paper's size. What it cannot show: the real robot's accuracy (the
    simulated noise was chosen to match the paper; only a bench run shows that)."""
    quiet = tmp_path / "quiet.toml"
    quiet.write_text("[sim]\nloadcell_noise_n = 0.0\nfriction_n = 0.0\n")
    q = json.loads(cli("calibrate", "forces", "--sim", "--json", "--config", quiet).stdout)
    assert abs(q["mean_error_g"]) < 0.05 and q["std_error_g"] < 0.1
    r = cli("calibrate", "forces", "--sim", "--json", "--plot", tmp_path / "fig13.png")
    d = json.loads(r.stdout)
    assert abs(d["mean_error_g"]) <= 0.34 and d["std_error_g"] <= 0.83
    assert d["std_error_g"] > 3 * q["std_error_g"]      # the noise is what makes the error
    assert len(d["tables"]) == 3 and all(len(t["rows"]) == 6 for t in d["tables"])
    a = d["tables"][0]["rows"][0]["actual_g"]
    assert np.hypot(*a) == pytest.approx(5.4, abs=1e-9)
    assert (tmp_path / "fig13.png").exists()


def test_tau_free_rescues_a_mismatched_robot():
    cfg = config.defaults().updated(sim={"stiffness_scale": 1.05, "theta_c_offset_deg": 1.0})
    trials = simulate_experiment_one(lambda psi: build_rig(cfg, psi))
    params = robot_params(cfg)
    model = error_table(trials, estimate_forces(trials, params, use_free=False))
    free = error_table(trials, estimate_forces(trials, params, use_free=True))
    assert abs(free["mean_error_g"]) <= 2 * 0.34 and free["std_error_g"] <= 2 * 0.83
    assert abs(model["mean_error_g"]) > 2 * 0.34 or model["std_error_g"] > 2 * 0.83


def test_forces_from_csv_equal_the_simulation(tmp_path):
    cfg = config.defaults()
    trials = simulate_experiment_one(lambda psi: build_rig(cfg, psi))
    p = tmp_path / "exp1.csv"
    lines = ["theta_l_deg,delta_deg,fx_n,fy_n,fz_n,tau1_n,tau2_n,tau3_n,tau_free1_n,tau_free2_n,tau_free3_n"]
    for i in range(len(trials.tau)):
        vals = [*np.degrees(trials.psi[i]), *trials.force[i], *trials.tau[i], *trials.tau_free[i]]
        lines.append(",".join(repr(float(v)) for v in vals))
    p.write_text("\n".join(lines) + "\n")
    d = json.loads(cli("calibrate", "forces", p, "--json").stdout)
    ref = error_table(trials, estimate_forces(trials, robot_params(cfg), use_free=False))
    assert d["mean_error_g"] == pytest.approx(ref["mean_error_g"], abs=1e-9)
    assert d["std_error_g"] == pytest.approx(ref["std_error_g"], abs=1e-9)
    assert "with_tau_free" in d


def test_forces_needs_data_or_sim():
    assert "either DATA.csv or --sim" in one_line_error(cli("calibrate", "forces"))


def test_loadcell_gains_recovered(tmp_path):
    p = tmp_path / "lc.toml"
    p.write_text("[sim]\nloadcell_gains = [1.1, 0.9, 1.0]\n")
    r = cli("calibrate", "loadcells", p, "--yes", "--mass-g", "200")
    assert r.returncode == 0, r.stderr
    snippet = r.stdout.split("Paste into your config:\n", 1)[1]
    gains = config.parse(snippet).loadcells.gains
    np.testing.assert_allclose(gains, [1 / 1.1, 1 / 0.9, 1.0], rtol=3e-3)


def test_forces_uses_the_configured_robot(tmp_path):
    base = json.loads(cli("calibrate", "forces", "--sim", "--json").stdout)
    p = tmp_path / "mis.toml"
    p.write_text("[sim]\nstiffness_scale = 1.05\ntheta_c_offset_deg = 1.0\n")
    mis = json.loads(cli("calibrate", "forces", "--sim", "--config", p, "--json").stdout)
    assert mis["std_error_g"] > 3 * base["std_error_g"]          # the model no longer matches the robot
    assert mis["with_tau_free"]["std_error_g"] <= 2 * 0.83
