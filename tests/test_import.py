"""Probing records from other robots: the CSV, the reduction, the scattered-point map,
and the files they make (``palpation import probing`` / ``export``)."""
import csv

import numpy as np
import pytest

import maps
from maps import probing, scanfile
from maps.scattered import build_scattered_map, hull_mask, log_marginal_likelihood, loo_residuals, posterior, \
    fit_hyperparameters
from palpation import config
from maps.scanfile import read_source
from palpation.importing import import_probing
from stage.sim.phantom import Inclusion, Phantom
from stage.sim.probing import CurvedSample, probing_records, scattered_places, write_csv
from tests.helpers import cli, one_line_error

HEADER = ",".join(probing.COLUMNS)


# -- the Gaussian process ------------------------------------------------------------------

def _field(P):
    return 0.2 + 0.8 * np.exp(-((P[:, 0] - 15) ** 2 + (P[:, 1] - 22) ** 2) / (2 * 3.0 ** 2))


def test_log_marginal_likelihood_gradient_is_the_finite_difference(rng):
    X = rng.uniform(0, 40, (80, 2))
    y = _field(X) + rng.normal(0, 0.01, len(X))
    for theta in (np.log([0.3, 5.0, 0.02]), np.log([0.05, 1.5, 0.1])):
        L, g, _ = log_marginal_likelihood(theta, X, y)
        eps = 1e-6
        fd = [(log_marginal_likelihood(theta + eps * e, X, y)[0] - log_marginal_likelihood(theta - eps * e, X, y)[0])
              / (2 * eps) for e in np.eye(3)]
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)


def test_the_posterior_recovers_a_smooth_field_and_knows_where_it_is_unsure(rng):
    X = rng.uniform(0, 40, (150, 2))
    y = _field(X) + rng.normal(0, 0.01, len(X))
    hyper = fit_hyperparameters(X, y)
    assert 0.004 < hyper.noise < 0.02                      # the noise put in: 0.01
    inner = rng.uniform(8, 32, (200, 2))
    mean, sd = posterior(hyper, X, y, inner)
    assert np.median(np.abs(mean - _field(inner))) < 0.01
    far = np.array([[80.0, 80.0]])
    m_far, sd_far = posterior(hyper, X, y, far)
    assert sd_far[0] > 5 * np.median(sd)                   # no data there: the prior's spread
    assert m_far[0] == pytest.approx(hyper.mean, abs=1e-6)
    # leave-one-out residuals by the closed form equal refitting without the point
    r = loo_residuals(hyper, X, y)
    for i in (0, 77):
        keep = np.arange(len(X)) != i
        alone = posterior(hyper, X[keep], y[keep], X[i:i + 1], std=False)[0][0]
        assert r[i] == pytest.approx(y[i] - alone, rel=1e-6, abs=1e-9)


def test_the_map_is_masked_to_the_probed_area_and_its_margin():
    X = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0], [5.0, 5.0]])
    g = np.arange(-3.0, 13.01, 0.5)
    m = hull_mask(X, g, g, 1.0)
    at = lambda x, y: m[int(np.argmin(abs(g - y))), int(np.argmin(abs(g - x)))]
    assert at(5, 5) and at(-1, 5) and at(11, 11) and at(10.5, -0.5)
    assert not at(-1.5, 5) and not at(5, 11.5) and not at(12, 12)


def test_a_scattered_map_of_a_constant_is_that_constant_and_is_checked_at_the_edge():
    x = np.array([0.0, 4.0, 0.0, 4.0, 2.0])
    y = np.array([0.0, 0.0, 4.0, 4.0, 2.0])
    m = build_scattered_map(x, y, np.full(5, 0.3), spacing_mm=0.5)
    assert np.nanmax(np.abs(m.stiffness - 0.3)) == 0 and np.isfinite(m.stiffness).sum() > 50
    with pytest.raises(ValueError, match="at least 4 usable points"):
        build_scattered_map(x[:3], y[:3], np.ones(3))
    with pytest.raises(ValueError, match="spacing_mm must be positive"):
        build_scattered_map(x, y, np.ones(5), spacing_mm=0)


# -- reading and reducing records ------------------------------------------------------------

def _ramp_csv(tmp_path, rows_per_point=None, name="p.csv", k=0.3, sign=1.0, extra_rows=()):
    """A tiny level record: 9 points 3 mm apart, each from 0.2 mm above contact to 1 mm deep."""
    lines = [HEADER]
    rng = np.random.default_rng(5)
    for i, (x, y) in enumerate([(x, y) for y in (0.0, 3.0, 6.0) for x in (0.0, 3.0, 6.0)]):
        for d in np.arange(0, 1.21, 0.1)[:rows_per_point]:
            f = k * max(0.0, d - 0.2) + rng.normal(0, 0.001)
            lines.append(f"p{i},{x},{y},{5.0 - d:.4f},0,0,1,0,0,{sign * f:.6f}")
    lines += list(extra_rows)
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_a_record_is_reduced_to_its_slope_with_the_noise_and_sign_measured(tmp_path):
    rec = probing.read_probing_csv(_ramp_csv(tmp_path))
    pts = probing.reduce_records(rec)
    assert pts.sign == 1.0 and "rises with depth at 9 of 9" in pts.sign_how
    np.testing.assert_allclose(pts.stiffness, 0.3, rtol=0.02)
    assert 0.0005 < pts.noise_n < 0.002                    # the noise put in: 0.001 N
    # contact: where the force first stands 5 sigmas above the first step (0.2 mm down)
    assert np.all((pts.contact_step >= 2) & (pts.contact_step <= 4))
    # the surface point: where the line meets zero force, 0.2 mm below the first step
    np.testing.assert_allclose(pts.surface_points[:, 2], 4.8, atol=0.03)
    # a level record: the surface coordinates are the data's own x, y (to the micrometre
    # the noise of the surface points tilts the fitted plane by)
    assert pts.frame.tilt_deg < 0.05
    np.testing.assert_allclose(pts.u, [p[0][0] for p in rec.positions], atol=1e-4)
    np.testing.assert_allclose(pts.v, [p[0][1] for p in rec.positions], atol=1e-4)
    flipped = probing.reduce_records(probing.read_probing_csv(_ramp_csv(tmp_path, sign=-1.0, name="m.csv")))
    assert flipped.sign == -1.0 and "falls with depth at 9 of 9" in flipped.sign_how
    np.testing.assert_allclose(flipped.stiffness, pts.stiffness, rtol=0.02)


def test_points_without_enough_contact_are_flagged_not_dropped(tmp_path):
    shallow = [f"q{j},20.0,20.0,{5.0 - d:.2f},0,0,1,0,0,{0.3 * max(0, d - 0.45):.5f}"
               for j, d in [(0, 0.0)] for d in np.arange(0, 0.51, 0.1)]   # two steps in contact
    air = [f"r,30.0,30.0,{5.0 - d:.2f},0,0,1,0,0,0.0" for d in np.arange(0, 0.51, 0.1)]
    pts = probing.reduce_records(probing.read_probing_csv(_ramp_csv(tmp_path, extra_rows=shallow + air)))
    assert len(pts.stiffness) == 11
    assert pts.flags[9] & scanfile.UNFIT and np.isnan(pts.stiffness[9])
    assert pts.flags[10] & scanfile.NO_CONTACT and np.isnan(pts.stiffness[10])
    assert np.isfinite(pts.stiffness[:9]).all()


@pytest.mark.parametrize("edit, needle", [
    (lambda L: [L[0].replace("nz,", "")] + L[1:], "line 1: missing column(s) nz"),
    (lambda L: L[:5] + [L[5].replace(",1,0,0,", ",1,0,0x,")] + L[6:], "line 6, column 'fy_n': '0x' is not a number"),
    (lambda L: L[:5] + [L[5].replace(",0,0,1,", ",0,0,nan,")] + L[6:], "line 6, column 'nz': nan is not a finite"),
    (lambda L: L[:14] + [L[14].replace(",0,0,1,", ",0,0,0,")] + L[15:], "line 15, columns nx,ny,nz: point 'p1' has a zero normal"),
    (lambda L: L[:5] + [L[5].replace(",0,0,1,", ",0,1,1,")] + L[6:], "line 6, columns nx,ny,nz: the normal of point 'p0' differs"),
    (lambda L: L[:4] + [L[5], L[4]] + L[6:], "line 6, columns x_mm,y_mm,z_mm: the depth of point 'p0' goes back"),
    (lambda L: L + [L[3]], "point 'p0' again (its rows began on line 2)"),
    (lambda L: L + ["solo,9.0,9.0,5.0,0,0,1,0,0,0.0"], "point 'solo' has one step"),
    (lambda L: L + [r.replace("p1,", "z9,") for r in L[14:27]], "point 'z9' starts where point 'p1' (line 15) does"),
    (lambda L: [L[0]], "has a header but no rows"),
])
def test_bad_records_are_one_line_naming_the_line_and_column(tmp_path, edit, needle):
    src = _ramp_csv(tmp_path)
    lines = src.read_text().splitlines()
    assert lines[14].startswith("p1,")
    src.write_text("\n".join(edit(lines)) + "\n")
    out = tmp_path / "o.h5"
    line = one_line_error(cli("import", "probing", src, "-o", out))
    assert str(src) in line and needle in line, line
    assert not out.exists() and not out.with_suffix(".png").exists()


def test_import_refuses_what_it_must_not_write_over(tmp_path):
    src = _ramp_csv(tmp_path)
    assert "is the records CSV, which this command reads" in one_line_error(cli("import", "probing", src, "-o", src))
    out = tmp_path / "o.h5"
    out.write_text("keep me")
    assert "already exists; use --force" in one_line_error(cli("import", "probing", src, "-o", out))
    assert out.read_text() == "keep me"
    wrong = one_line_error(cli("import", "probing", src, "-o", tmp_path / "w.h5", "--force-sign", "minus"))
    assert "only 0 of 9 points give a stiffness" in wrong and "--force-sign" in wrong


# -- the simulated rig's own records ----------------------------------------------------------

TILTED = """
[scan]
x_mm = [2.0, 32.0]
y_mm = [2.0, 22.0]
step_mm = 1.0

[sim]
seed = 11
time_scale = 0.0

[sim.phantom]
size_mm = [34.0, 24.0, 15.0]
surface_tilt_deg = [1.0, -0.6]
surface_bow_mm = 0.2

[[sim.phantom.inclusions]]
center_mm = [11.0, 10.0]
diameter_mm = 9.5
depth_mm = 0.5

[[sim.phantom.inclusions]]
center_mm = [24.0, 14.0]
diameter_mm = 6.5
depth_mm = 0.5
"""


@pytest.fixture(scope="module")
def rig_records(tmp_path_factory):
    d = tmp_path_factory.mktemp("rig")
    (d / "job.toml").write_text(TILTED)
    assert cli("scan", d / "job.toml", "-o", d / "scan.h5", "--no-plot", timeout=300).returncode == 0
    r = cli("export", d / "scan.h5", "-o", d / "rig.csv")
    assert r.returncode == 0, r.stderr
    r = cli("import", "probing", d / "rig.csv", "-o", d / "imported.h5", timeout=300)
    assert r.returncode == 0, r.stderr
    return d, r.stdout


def test_the_rig_records_imported_give_the_simulated_stiffness_and_the_inclusions(rig_records):
    d, out = rig_records
    cfg = config.load(d / "job.toml")
    from palpation.factory import build_phantom
    ph = build_phantom(cfg)
    scan_s = maps.read_samples(d / "scan.h5")
    imp = maps.read_samples(d / "imported.h5")
    assert len(imp.x) == scan_s.done.sum() and imp.usable.all()
    truth = ph.stiffness(scan_s.x, scan_s.y)            # the export keeps the scan's order
    assert np.median(np.abs(imp.stiffness / truth - 1)) <= 0.02
    # the rig's ramps start in contact: all their points are fitted, by the same fit the
    # scan used, so the import gives the scan's own stiffness back; but where the Hertz
    # contact fitted a ramp better than the line did, the slope starts at that contact (in
    # the scan: a dense ramp fitting Hertz better; in the import: a record it explains
    # decisively better), which on this linear phantom happens by chance, rarely
    record_span = np.nanmax(imp.depths, axis=1) - np.nanmin(imp.depths, axis=1)
    # (the contact found may lie before the record's first step or after it: either way the
    # slope's span is not the record's)
    from_hertz = ~np.isclose(imp.stiffness_span, record_span, rtol=1e-9, atol=0) | \
        (scan_s.stiffness_span[scan_s.done] != cfg.probe.depth_mm)
    assert from_hertz.mean() < 0.01
    np.testing.assert_allclose(imp.stiffness[~from_hertz], scan_s.stiffness[scan_s.done][~from_hertz], rtol=1e-9)
    np.testing.assert_allclose(imp.stiffness_span[~from_hertz], record_span[~from_hertz], rtol=1e-9)
    # the surface coordinates of a 1.2 degree tilt are the stage's, to a few micrometres
    assert np.max(np.hypot(imp.x - scan_s.x, imp.y - scan_s.y)) < 0.02
    sc = maps.score(maps.load(d / "imported.h5").inclusions, ph.to_dict()["inclusions"])
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc
    assert sc["mean_center_error_mm"] < 0.3
    assert "normal force detected: f . n rises with depth" in out and "2 inclusion(s)" in out


def test_an_imported_file_works_with_every_command_and_says_where_it_came_from(rig_records, tmp_path):
    d, _ = rig_records
    f = d / "imported.h5"
    info = cli("info", f)
    assert info.returncode == 0, info.stderr
    assert "imported from rig.csv" in info.stdout and "sha256" in info.stdout
    assert "above the plane fitted to it" in info.stdout
    src = read_source(f)
    assert src["rows"] == sum(1 for _ in open(d / "rig.csv")) - 1
    for kind in ("surface", "heatmap", "path", "height"):
        r = cli("show", f, "--kind", kind, "-o", tmp_path / f"{kind}.png")
        assert r.returncode == 0, (kind, r.stderr)
        assert (tmp_path / f"{kind}.png").read_bytes()[:4] == b"\x89PNG"
    stored = maps.load(f)
    assert "stiffness_std" not in stored.metadata and stored.metadata["std"].shape == stored.stiffness.shape
    det = cli("detect", f, "--json", "--store")
    assert det.returncode == 0, det.stderr
    import json
    found = json.loads(det.stdout)
    assert len(found["inclusions"]) == 2 and found["stored"] is True
    # the export of an imported file is its original record, value for value
    r = cli("export", f, "-o", tmp_path / "again.csv")
    assert r.returncode == 0, r.stderr
    a = list(csv.reader(open(d / "rig.csv")))
    b = list(csv.reader(open(tmp_path / "again.csv")))
    assert a[0] == b[0] and len(a) == len(b)
    np.testing.assert_array_equal(np.array([r[1:] for r in a[1:]], float), np.array([r[1:] for r in b[1:]], float))
    assert [r[0] for r in a[1:]] == [r[0] for r in b[1:]]
    # map rebuilds the same posterior; a lattice-only option is refused
    before = stored.stiffness
    assert cli("map", f).returncode == 0
    np.testing.assert_allclose(maps.load(f).stiffness, before, rtol=1e-9, equal_nan=True)
    assert "--smoothing is for raster scans; an imported file" in one_line_error(cli("map", f, "--smoothing", "1"))


def test_a_fixed_surface_scan_has_no_ramps_to_export(tmp_path):
    (tmp_path / "job.toml").write_text(TILTED.replace("[sim]", "[probe]\nsurface = \"fixed\"\n\n[sim]")
                                       .replace("x_mm = [2.0, 32.0]", "x_mm = [2.0, 10.0]"))
    assert cli("scan", tmp_path / "job.toml", "-o", tmp_path / "s.h5", "--no-plot").returncode == 0
    line = one_line_error(cli("export", tmp_path / "s.h5", "-o", tmp_path / "s.csv"))
    assert "no force-depth ramps to export" in line and not (tmp_path / "s.csv").exists()


# -- a curved, tilted sample probed along its normals ------------------------------------------

@pytest.mark.parametrize("seed", [3, 4])
def test_a_curved_surface_maps_without_distorting_where_the_inclusions_are(tmp_path, seed):
    rng = np.random.default_rng(seed)
    ph = Phantom(size_mm=(50.0, 40.0, 15.0), seed=seed,
                 inclusions=(Inclusion((15.0, 14.0), 12.69, 0.5), Inclusion((35.0, 26.0), 9.51, 0.5)))
    sample = CurvedSample(ph, bow_x_mm=10.0, bow_y_mm=3.0, tilt_deg=15.0)    # 13 mm of height over 50 mm
    places = scattered_places(sample, 4.0, rng)                            # about every 4 mm, ragged edges
    write_csv(probing_records(sample, places, rng, sign=-1.0), tmp_path / "liver.csv")
    res = import_probing(config.defaults(), tmp_path / "liver.csv", tmp_path / "liver.h5", save_picture=False)
    assert "falls with depth" in res.sign_how and res.usable == len(places)
    assert res.height_range_mm > 9
    src = read_source(tmp_path / "liver.h5")
    frame = probing.SurfaceFrame(*(np.array(src["frame"][k]) for k in ("origin", "e1", "e2", "e3")))
    assert abs(frame.tilt_deg - 15.0) < 3.0
    truth = []
    for inc in ph.inclusions:     # where each ball lies in the surface's own coordinates
        u, v, _ = frame.coordinates(sample.surface_point(*inc.center_mm))
        truth.append({"center_mm": [float(u), float(v)], "diameter_mm": inc.diameter_mm})
    sc = maps.score(res.inclusions, truth)
    assert sc["recall"] == 1.0 and sc["precision"] == 1.0, sc
    for t, i in zip(truth, sorted(res.inclusions, key=lambda i: -i.diameter_mm)):
        assert np.hypot(i.center_mm[0] - t["center_mm"][0], i.center_mm[1] - t["center_mm"][1]) <= 0.5
        assert abs(i.diameter_mm - t["diameter_mm"]) <= 1.5
    # the map lies over the probed area only
    m = maps.load(tmp_path / "liver.h5")
    area = np.isfinite(m.stiffness).sum() * m.spacing_mm ** 2
    from scipy.spatial import ConvexHull
    hull = ConvexHull(np.column_stack([maps.read_samples(tmp_path / "liver.h5").x,
                                       maps.read_samples(tmp_path / "liver.h5").y])).volume
    assert hull < area < 1.25 * hull


def test_an_imported_file_is_not_a_scan_to_resume_and_a_scan_file_is_not_a_csv(rig_records, tmp_path):
    d, _ = rig_records
    line = one_line_error(cli("scan", "--resume", "-o", d / "imported.h5"))
    assert "was imported from probing records" in line and "no scan to resume" in line
    line = one_line_error(cli("import", "probing", d / "scan.h5", "-o", tmp_path / "x.h5"))
    assert "is an HDF5 file (a scan file?), not a probing CSV" in line and not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("edit, needle", [
    (lambda L: [L[0] + ",fz_n"] + [r + ",9.9" for r in L[1:]], "column(s) fz_n appear twice"),
    (lambda L: L[:3] + [L[3] + ",1,2"] + L[4:], "line 4: 12 values, the header has 10 columns"),
    (lambda L: L[:3] + [L[3] + ","] + L[4:], "line 4: 11 values, the header has 10 columns"),
    (lambda L: L[:3] + [L[3].rsplit(",", 1)[0] + ",1_0"] + L[4:], "line 4, column 'fz_n': '1_0' is not a number"),
    (lambda L: [";".join(L[0].split(","))] + L[1:], "the columns look separated by ';'"),
    (lambda L: [L[0]] + [r.replace(",0,0,1,", ",0,0,-1,") for r in L[1:]], "the normals point into it"),
    (lambda L: [L[0]] + L[1:40], "has 3 probed point(s); a map needs at least 4"),
])
def test_more_bad_records(tmp_path, edit, needle):
    src = _ramp_csv(tmp_path)
    src.write_text("\n".join(edit(src.read_text().splitlines())) + "\n")
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "o.h5"))
    assert needle in line, line
    assert not (tmp_path / "o.h5").exists()


def test_records_that_cannot_be_a_map_say_why(tmp_path):
    src = _ramp_csv(tmp_path)
    lines = src.read_text().splitlines()
    # positions in metres: the points are 3 micrometres apart
    metres = [lines[0]] + [",".join([r.split(",")[0]] + [f"{float(v) / 1000:.9g}" for v in r.split(",")[1:4]]
                                    + r.split(",")[4:]) for r in lines[1:]]
    (tmp_path / "m.csv").write_text("\n".join(metres) + "\n")
    assert "are the positions in mm" in one_line_error(cli("import", "probing", tmp_path / "m.csv",
                                                           "-o", tmp_path / "m.h5"))
    # all on one line
    line_rows = [lines[0]] + [r for r in lines[1:] if r.split(",")[2] == "0.0"] + \
        [r.replace("p1,", "q1,").replace(",3.0,0.0,", ",9.0,0.0,") for r in lines[1:] if r.startswith("p1,")]
    (tmp_path / "l.csv").write_text("\n".join(line_rows) + "\n")
    assert "lie on one line" in one_line_error(cli("import", "probing", tmp_path / "l.csv", "-o", tmp_path / "l.h5"))
    # ramps shorter than asked for
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "s.h5", "--min-contact-steps", "99"))
    assert "fewer than 99 steps in contact" in line and "the longest ramp has 13 steps" in line
    # any length of normal but zero is a direction
    tiny = [lines[0]] + [r.replace(",0,0,1,", ",0,0,1e-200,") for r in lines[1:]]
    (tmp_path / "t.csv").write_text("\n".join(tiny) + "\n")
    r = cli("import", "probing", tmp_path / "t.csv", "-o", tmp_path / "t.h5", "--no-plot")
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr


def test_export_writes_over_nothing_it_should_not_and_keeps_the_normals_as_recorded(tmp_path):
    rng = np.random.default_rng(8)
    ph = Phantom(size_mm=(30.0, 24.0, 15.0), seed=8, inclusions=(Inclusion((15.0, 12.0), 9.51, 0.5),))
    sample = CurvedSample(ph, bow_x_mm=4.0, bow_y_mm=2.0, tilt_deg=10.0)
    rows = probing_records(sample, scattered_places(sample, 3.0, rng), rng)
    rows = [(r[0], *r[1:4], *(2.5 * np.array(r[4:7])), *r[7:]) for r in rows]   # normals of length 2.5
    write_csv(rows, tmp_path / "a.csv")
    assert cli("import", "probing", tmp_path / "a.csv", "-o", tmp_path / "a.h5", "--no-plot").returncode == 0
    out = tmp_path / "b.csv"
    out.write_text("mine")
    assert "already exists; use --force" in one_line_error(cli("export", tmp_path / "a.h5", "-o", out))
    assert out.read_text() == "mine"
    assert cli("export", tmp_path / "a.h5", "-o", out, "--force").returncode == 0
    a = np.array([r[1:] for r in list(csv.reader(open(tmp_path / "a.csv")))[1:]], float)
    b = np.array([r[1:] for r in list(csv.reader(open(out)))[1:]], float)
    np.testing.assert_array_equal(a, b)                  # normals too, as recorded (length 2.5)
    assert np.allclose(np.linalg.norm(b[:, 3:6], axis=1), 2.5, atol=1e-5)
    scan_like = tmp_path / "c.h5"
    scan_like.write_bytes((tmp_path / "a.h5").read_bytes())
    line = one_line_error(cli("export", tmp_path / "a.h5", "-o", scan_like, "--force"))
    assert "is an HDF5 file" in line and scan_like.read_bytes() == (tmp_path / "a.h5").read_bytes()


def test_sigterm_during_an_import_leaves_nothing(rig_records, tmp_path):
    import signal

    from tests.helpers import go_on, popen, stopped
    d, _ = rig_records
    out = tmp_path / "t.h5"
    # stopped with its temporary file open in h5py (the scan file is made there, whole,
    # then renamed): the signal lands there (tests/paused.py)
    p = popen("import", "probing", d / "rig.csv", "-o", out, pause="h5=1")
    stopped(p)
    assert [x.name for x in tmp_path.iterdir() if x.name.startswith("t.h5.palpation-")], list(tmp_path.iterdir())
    p.send_signal(signal.SIGTERM)
    go_on(p)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 1 and "terminated (SIGTERM)" in err and "nothing was written" in err, err
    assert sorted(x.name for x in tmp_path.iterdir()) == []


def test_detecting_on_a_scattered_map_without_its_samples_warns(rig_records):
    d, _ = rig_records
    m = maps.load(d / "imported.h5")
    with pytest.warns(UserWarning, match="give scattered="):
        maps.detect_inclusions(m)
    s = maps.read_samples(d / "imported.h5")
    u = s.usable
    found = maps.detect_inclusions(m, scattered=(s.x[u], s.y[u], s.stiffness[u]))
    assert len(found) == 2
    with pytest.raises(ValueError, match="not both"):
        maps.detect_inclusions(m, samples=(s.x[u], s.y[u], s.stiffness[u]), scattered=(s.x[u], s.y[u], s.stiffness[u]))


def test_what_is_wrong_is_named_for_what_it_is(tmp_path):
    assert "is a directory, not a probing CSV" in one_line_error(cli("import", "probing", tmp_path, "-o",
                                                                     tmp_path / "o.h5"))
    src = _ramp_csv(tmp_path)
    lines = src.read_text().splitlines()
    # a quoted point name holding a line break: the line numbers stay the file's
    quoted = [lines[0], '"p\n0",' + lines[1].split(",", 1)[1]] + lines[2:5] + [lines[5].replace(",0,0,1,", ",0,0,x,")]
    (tmp_path / "q.csv").write_text("\n".join(quoted) + "\n")
    assert "line 7, column 'nz'" in one_line_error(cli("import", "probing", tmp_path / "q.csv", "-o", tmp_path / "q.h5"))
    # a probe that never moves
    still = [lines[0]] + [",".join(r.split(",")[:3] + ["5.0"] + r.split(",")[4:]) for r in lines[1:]]
    (tmp_path / "s.csv").write_text("\n".join(still) + "\n")
    assert "every depth is 0" in one_line_error(cli("import", "probing", tmp_path / "s.csv", "-o", tmp_path / "s.h5"))
    assert "is a directory; give the path of the file to write" in one_line_error(cli("export", tmp_path / "q.csv", "-o", tmp_path))


def _field_points(rng, n):
    X = rng.uniform([0.0, 0.0], [20.0, 16.0], (n, 2))
    y = 0.2 + 0.3 * np.exp(-((X[:, 0] - 10) ** 2 + (X[:, 1] - 8) ** 2) / 8.0) + rng.normal(0, 0.01, n)
    return X, y


def test_the_local_posterior_is_the_exact_one_with_every_point_and_close_with_its_neighbours(rng):
    from maps.scattered import GPHyper, local_loo_residuals, local_posterior
    X, y = _field_points(rng, 700)
    hyper = GPHyper(0.2, 0.1, 3.5, 0.01, float("nan"))
    G = np.column_stack([a.ravel() for a in np.meshgrid(np.arange(0.5, 19.5, 0.25), np.arange(0.5, 15.5, 0.25))])
    m0, s0 = posterior(hyper, X, y, G)
    m1, s1 = local_posterior(hyper, X, y, G, neighbours=len(X))      # every point: eqs. 2.25-2.26 themselves
    np.testing.assert_allclose(m1, m0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(s1, s0, rtol=1e-6)
    few_X, few_y = X[:120], y[:120]      # (n solves of n - 1 points each: a small set)
    np.testing.assert_allclose(local_loo_residuals(hyper, few_X, few_y, neighbours=len(few_X) - 1),
                               loo_residuals(hyper, few_X, few_y), rtol=0, atol=1e-9)
    m2, s2 = local_posterior(hyper, X, y, G)                         # the default neighbourhood: a third of them
    assert np.max(np.abs(m2 - m0)) < 0.2 * hyper.noise and np.max(np.abs(s2 / s0 - 1)) < 0.03
    few, _ = local_posterior(hyper, X, y, G, neighbours=32)
    assert np.max(np.abs(few - m0)) > np.max(np.abs(m2 - m0))        # fewer neighbours, further off


def test_a_map_of_more_points_than_the_exact_posterior_takes_is_local_and_bounded(rng):
    import tracemalloc

    from maps.scattered import EXACT_POINTS
    X, y = _field_points(rng, EXACT_POINTS + 2000)
    tracemalloc.start()
    try:
        m = build_scattered_map(X[:, 0], X[:, 1], y, spacing_mm=0.2)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert m.metadata["gp_posterior"] == "local" and "nearest points" in m.metadata["method"]
    assert peak < len(X) ** 2 * 8       # less than one n x n matrix (128 MB; the exact posterior makes four)
    std = m.metadata["std"]
    inside = np.isfinite(m.stiffness)
    assert inside.mean() > 0.8 and np.all(np.isfinite(std[inside])) and np.all(std[inside] > 0)
    # the ball is where it was put, as high as it was made
    j = np.unravel_index(np.nanargmax(m.stiffness), m.stiffness.shape)
    assert abs(m.x[j[1]] - 10) < 0.5 and abs(m.y[j[0]] - 8) < 0.5 and abs(np.nanmax(m.stiffness) - 0.5) < 0.02


# -- tissue that answers a round tip nonlinearly -------------------------------------------------

@pytest.fixture(scope="module")
def hertzian(tmp_path_factory):
    """Records of a Hertzian sample (a 1 mm spherical tip, 100 kPa everywhere) that begin
    0.2 mm in contact, as another lab's protocol starts each point at a light contact."""
    d = tmp_path_factory.mktemp("hertz")
    rng = np.random.default_rng(11)
    ph = Phantom(size_mm=(30.0, 20.0, 15.0), seed=11, inclusions=(), contact="hertz", probe_radius_mm=1.0,
                 nonuniformity=0.0, spikes=0)
    sample = CurvedSample(ph, bow_x_mm=0.0, bow_y_mm=0.0, tilt_deg=0.0)
    places = scattered_places(sample, 3.0, rng)
    write_csv(probing_records(sample, places, rng, lift_mm=-0.2, depth_mm=1.0, step_mm=0.05, noise_n=0.002),
              d / "h.csv")
    (d / "layer.toml").write_text("[sample]\nthickness_mm = 15.0\n")   # the strip over its support
    return d, len(places)


def test_hertzian_records_that_begin_in_contact_give_the_modulus_and_keep_their_first_steps(hertzian):
    d, n = hertzian
    r = cli("import", "probing", d / "h.csv", "-o", d / "h.h5", "--tip-radius-mm", "1.0", "--no-plot",
            "--config", d / "layer.toml")
    assert r.returncode == 0, r.stderr
    assert f"{n} with a Hertz modulus (median" in r.stdout
    s = maps.read_samples(d / "h.h5")
    assert np.isfinite(s.modulus).all() and np.isfinite(s.modulus_std).all()
    err = s.modulus / 100.0 - 1
    assert np.median(np.abs(err)) < 0.03
    assert np.all(np.abs(err) < 4 * s.modulus_std / 100.0 + 0.01)
    # the contact is before each record's first step: every step is in the slope, and
    # the span reaches back to the contact (0.8 mm of record + 0.2 mm before it)
    record_span = np.nanmax(s.depths, axis=1) - np.nanmin(s.depths, axis=1)
    np.testing.assert_allclose(s.stiffness_span, record_span + 0.2, atol=0.03)
    # the map carries the modulus beside the stiffness, on its grid
    m = maps.load(d / "h.h5")
    assert m.metadata["modulus"].shape == m.stiffness.shape
    inside = np.isfinite(m.stiffness)
    assert np.nanmedian(m.metadata["modulus"][inside]) == pytest.approx(100.0, rel=0.03)
    assert np.isfinite(m.metadata["modulus_std"][inside]).all()


def test_a_layer_read_as_a_half_space_reads_stiff(hertzian):
    """Without the strip's thickness the thin-layer stiffening is taken for modulus: 1 mm
    into 15 mm of silicone bonded to its support reads about 9 % stiff (Dimitriadis et
    al.'s factor at chi = sqrt(R d) / h = 0.07)."""
    d, _ = hertzian
    half = import_probing(config.defaults(), d / "h.csv", d / "half.h5", tip_radius_mm=1.0, save_picture=False)
    layer = import_probing(config.load(d / "layer.toml"), d / "h.csv", d / "layer.h5", tip_radius_mm=1.0,
                           save_picture=False)
    assert layer.modulus_median_kpa == pytest.approx(100.0, rel=0.03)
    assert 1.05 < half.modulus_median_kpa / layer.modulus_median_kpa < 1.13


def test_a_wrong_tip_radius_scales_the_modulus_as_hertz_says(hertzian):
    """E ~ 1 / sqrt(R): the same records read with a 4 mm tip give half the modulus."""
    d, _ = hertzian
    a = import_probing(config.defaults(), d / "h.csv", d / "a.h5", tip_radius_mm=1.0, save_picture=False, force=True)
    b = import_probing(config.defaults(), d / "h.csv", d / "b.h5", tip_radius_mm=4.0, save_picture=False, force=True)
    assert b.modulus_median_kpa == pytest.approx(a.modulus_median_kpa / 2.0, rel=1e-6)


@pytest.mark.parametrize("flag, value, needle", [("--tip-radius-mm", "0", "--tip-radius-mm must be"),
                                                 ("--poisson", "0.7", "--poisson must be")])
def test_bad_mechanics_flags_are_one_line(hertzian, flag, value, needle):
    d, _ = hertzian
    line = one_line_error(cli("import", "probing", d / "h.csv", "-o", d / "x.h5", flag, value))
    assert needle in line and value in line and not (d / "x.h5").exists()
