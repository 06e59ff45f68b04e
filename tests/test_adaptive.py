"""Adaptive palpation: the coarse pass's coverage, the level-set batches, the stopping
rule and the budget, deterministic replay after kill -9, and the scan file it leaves."""
import json

import h5py
import numpy as np
import pytest

import maps
from palpation import config
from palpation.adaptive import AdaptivePlan, _short_path, auto_coarse_step, coarse_covering_radius, coarse_pattern
from palpation.plan import GridPlan
from palpation.planning import make_plan
from tests.helpers import cli, one_line_error, small_config
from tests.test_scan import killed_at, measured

ADAPTIVE = "\n[scan]\nstrategy = \"adaptive\"\n[detect]\nmin_diameter_mm = 5.0\n"


@pytest.mark.parametrize("diameter, shape", [(5.0, (26, 51)), (3.0, (21, 63)), (8.0, (41, 81)), (5.0, (7, 9)),
                                             (4.5, (26, 51)), (4.0, (21, 40))])
def test_coarse_pass_leaves_no_hole_for_the_smallest_inclusion(diameter, shape):
    c = auto_coarse_step(diameter, 1.0, shape)
    pts = np.array(coarse_pattern(shape, int(c)), float)
    ny, nx = shape
    J, I = np.mgrid[0:ny, 0:nx]
    lattice = np.column_stack([J.ravel(), I.ravel()]).astype(float)
    d = np.min(np.linalg.norm(lattice[:, None, :] - pts[None, :, :], axis=-1), axis=1)
    # every lattice point within half the smallest diameter of a probe: a ball of that
    # size anywhere has a probe over it
    assert d.max() <= diameter / 2 + 1e-9
    assert len(set(map(tuple, pts))) == len(pts)            # no point twice
    assert len(pts) < 0.3 * ny * nx if diameter >= 5 else True


def test_auto_coarse_step_is_the_largest_that_leaves_no_hole():
    assert auto_coarse_step(5.0, 1.0) == 4.0
    assert auto_coarse_step(4.5, 1.0) == 4.0     # rounded down to an even step it was 2 mm: 26 % of the lattice
    assert auto_coarse_step(4.0, 1.0) == 3.0     # an odd step where it holds
    assert auto_coarse_step(3.0, 1.0) == 2.0
    assert auto_coarse_step(10.0, 0.5) == 8.0
    assert auto_coarse_step(1.0, 1.0) == 2.0     # at least two steps
    # the largest: one step more leaves a lattice point farther than d / 2 from every probe
    for d in (4.0, 4.5, 5.0, 6.0, 8.0, 11.0):
        c = int(auto_coarse_step(d, 1.0, (31, 61)))
        assert coarse_covering_radius((31, 61), c) <= d / 2 < coarse_covering_radius((31, 61), c + 1)


def test_short_path_orders_a_batch_no_longer_than_nearest_neighbour():
    rng = np.random.default_rng(11)
    Q = rng.uniform(0, 40, (12, 2))
    start = np.array([0.0, 0.0])
    labels = list(range(100, 112))
    order = _short_path(Q, start, labels)
    assert sorted(order) == labels
    pts = np.vstack([start, Q[[labels.index(o) for o in order]]])
    length = np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1))
    # nearest neighbour alone, for comparison
    left, cur, nn = list(range(12)), start, 0.0
    while left:
        j = min(left, key=lambda q: np.linalg.norm(Q[q] - cur))
        nn += np.linalg.norm(Q[j] - cur)
        cur = Q[j]
        left.remove(j)
    assert length <= nn + 1e-9


def _bump(P, centre=(20.0, 12.0), radius=4.0, rng=None):
    """A stiffness field: 0.2 N/mm silicone with 3 % noise, a raised disk."""
    r = np.hypot(P[:, 0] - centre[0], P[:, 1] - centre[1])
    k = 0.2 + 0.4 * np.clip(1 - (r / radius) ** 2, 0, None)
    return k * (1 + 0.03 * rng.standard_normal(len(P)))


def _drive(plan, field):
    """Run ``plan`` to its end on ``field`` (one value per lattice point); the history."""
    history = {}
    while (step := plan.next_step(history)) is not None:
        assert step.index not in history
        history[step.index] = float(field[step.index])
    return history


def test_plan_probes_the_inclusion_and_stops_with_every_point_classified():
    plan = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0)
    P = plan.candidate_points()
    field = _bump(P, rng=np.random.default_rng(5))
    history = _drive(plan, field)
    idx = np.array(sorted(history))
    assert len(plan.coarse) < len(idx) < 0.5 * len(P)
    # the inclusion's edge is probed more densely than the rest of the field
    r = np.hypot(P[:, 0] - 20.0, P[:, 1] - 12.0)
    edge = np.abs(r - 4.0) < 2.0
    assert np.isin(np.nonzero(edge)[0], idx).mean() > 2 * np.isin(np.nonzero(~edge)[0], idx).mean()
    # the stopping rule: on the final values, nothing is left to classify
    assert plan._choose(history) == []
    # and a fresh plan on the same field takes the same probes in the same order
    again = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0)
    assert _drive(again, field) == history and again.batches == plan.batches


def test_plan_replays_a_partial_history_to_the_same_next_points():
    P = GridPlan((0.0, 40.0), (0.0, 24.0), 1.0).points
    field = _bump(P, rng=np.random.default_rng(6))
    full = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0)
    history = _drive(full, field)
    order = [i for b in full.batches for i in b]
    assert sorted(order) == sorted(history)
    for cut in (len(full.coarse) - 3, len(full.coarse) + 5, len(order) - 2):
        fresh = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0)
        part = {i: history[i] for i in order[:cut]}
        assert fresh.next_step(part).index == order[cut]


def test_budget_caps_the_probes():
    plan = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0, budget=0)
    n_coarse = len(plan.coarse)
    capped = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0, budget=n_coarse + 5)
    field = _bump(plan.candidate_points(), rng=np.random.default_rng(7))
    assert len(_drive(capped, field)) == n_coarse + 5
    with pytest.raises(ValueError, match="budget = 10 is below the"):
        AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0, budget=10)


def test_flat_silicone_needs_the_coarse_pass_alone():
    plan = AdaptivePlan((0.0, 40.0), (0.0, 24.0), 1.0, coarse_step_mm=4.0)
    rng = np.random.default_rng(8)
    field = 0.2 * (1 + 0.03 * rng.standard_normal(len(plan.candidate_points())))
    history = _drive(plan, field)
    assert len(history) <= len(plan.coarse) + plan.batch


@pytest.mark.parametrize("extra, needle", [
    ('[scan]\nstrategy = "adaptive"\nbudget = 5', "[scan] budget = 5 is below the"),
    ('[scan]\nstrategy = "adaptive"\ncoarse_step_mm = 2.5', "[scan] coarse_step_mm = 2.5 must be a whole multiple"),
    ('[scan]\nstrategy = "adaptive"\nconfidence = 1.0', "[scan] confidence must be in (0.5, 1)"),
    ('[scan]\nstrategy = "spiral"', "[scan] strategy must be one of 'raster', 'adaptive'"),
    ('[scan]\nstrategy = "adaptive"\nstep_mm = 0.04', "(100,651 points) is over the 100,000 an adaptive plan chooses from"),
    ('[scan]\nstrategy = "adaptive"\ncoarse_step_mm = 20.0', "[scan] coarse_step_mm = 20 leaves up to 8.06226 mm between a "
     "point and its nearest probe, more than [detect] min_diameter_mm = 3: a ball that size could be missed; use at most 5 mm"),
    ('[scan]\nstrategy = "adaptive"\nx_mm = [4.0, 7.0]\ny_mm = [4.0, 7.0]', "is too small a field for an adaptive scan"),
])
def test_bad_adaptive_keys_are_one_line_errors(tmp_path, extra, needle):
    line = one_line_error(cli("scan", small_config(tmp_path, extra="\n" + extra), "--dry-run"))
    assert needle in line


def test_dry_run_prints_the_coarse_pass_and_the_bounds(tmp_path):
    r = cli("scan", small_config(tmp_path, extra=ADAPTIVE.replace("[detect]", "budget = 60\n[detect]")), "--dry-run", "--plot", tmp_path / "p.png")
    assert r.returncode == 0, r.stderr
    assert "Plan: adaptive on the 17 x 11 lattice (187 points" in r.stdout
    assert "a coarse pass of " in r.stdout and "to 60 probes" in r.stdout
    assert "whole scan: " in r.stdout and (tmp_path / "p.png").stat().st_size > 0


def test_kill_9_then_resume_equals_the_uninterrupted_adaptive_scan(tmp_path):
    cfg = small_config(tmp_path, extra=ADAPTIVE)
    ref_cfg = small_config(tmp_path, extra=ADAPTIVE, name="ref.toml")
    ref_out = tmp_path / "ref.h5"
    r = cli("scan", ref_cfg, "-o", ref_out, "--no-plot")
    assert r.returncode == 0, r.stderr
    ref = maps.read_samples(ref_out)
    n = int(ref.done.sum())
    coarse = len(make_plan(config.load(ref_cfg))[0].coarse)
    assert coarse < n < len(ref.x)     # refined beyond the coarse pass, far from the whole lattice
    out = tmp_path / "k.h5"
    killed_at(cfg, out, coarse + 3)     # inside the first refinement batch
    assert measured(out) == coarse + 3 < n
    # the points so far, before any map is stored: detected on their posterior, as the
    # engine would (not on maps.load's lattice stand-in, which has no sample noise)
    r = cli("detect", out, "--json")
    assert r.returncode == 0 and "sample_noise" not in r.stderr, r.stderr
    assert json.loads(r.stdout)["noise_n_per_mm"] > 0
    r = cli("scan", cfg, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    got = maps.read_samples(out)
    for name in ("x", "y", "stiffness", "flags", "surface_z", "normal_force"):
        np.testing.assert_array_equal(getattr(got, name), getattr(ref, name), err_msg=name)

    def order(s):
        d = np.nonzero(s.done)[0]
        return d[np.argsort(s.time[d], kind="stable")].tolist()
    assert order(got) == order(ref)
    # the map: a posterior with its standard deviation beside it, as an NXdata auxiliary signal
    with h5py.File(out, "r") as f:
        g = f["entry/map"]
        assert list(g.attrs["auxiliary_signals"]) == ["stiffness_std"]
        assert g["stiffness_std"].shape == g["stiffness"].shape
        assert np.nanmin(g["stiffness_std"][()]) >= 0
    m = maps.load(out)
    assert m.stiffness.shape == (101, 161)             # the raster's map grid, at 0.1 mm
    assert not np.isnan(m.stiffness).any()             # the coarse pass reaches all four corners
    info = cli("info", out).stdout
    assert f"{len(ref.x) - n} lattice points not measured were not needed" in info
    found = json.loads(cli("detect", out, "--json").stdout)
    assert found["score"]["recall"] == 1.0 and found["score"]["precision"] == 1.0
    assert cli("show", out, "--kind", "path", "-o", tmp_path / "path.png").returncode == 0
    # resuming the complete adaptive scan moves nothing
    r = cli("scan", cfg, "-o", out, "--resume", "--no-plot")
    assert r.returncode == 0 and "already complete" in r.stdout
