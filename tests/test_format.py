"""The scan file's layout: format 4 (force and moment, the instrument and the sample
described, each ramp's contact mechanics) and files of formats 2 (one (n, 6) wrench)
and 3 (no mechanics), which still read, resume, map, detect and export. The older
files in tests/data were written by the palpation versions before formats 3 and 4 (see
tests/data/README.md)."""
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

import maps
from maps import scanfile
from tests.helpers import cli, one_line_error

DATA = Path(__file__).parent / "data"


@pytest.fixture
def v2(tmp_path):
    for name in ("format2_complete.h5", "format2_interrupted.h5", "format2.toml"):
        shutil.copy(DATA / name, tmp_path / name)
    return tmp_path


def _raw_wrench(path):
    with h5py.File(path, "r") as f:
        assert f["entry"].attrs["format_version"] == 2 and "force" not in f["entry/samples"]
        return f["entry/samples/wrench"][...]


def test_format2_reads_with_the_wrench_split(v2):
    path = v2 / "format2_complete.h5"
    w = _raw_wrench(path)
    s = maps.read_samples(path)
    assert s.done.all() and len(s.x) == 99
    np.testing.assert_array_equal(s.force, w[:, :3])
    np.testing.assert_array_equal(s.moment, w[:, 3:])
    np.testing.assert_array_equal(s.wrench, w)
    assert np.isfinite(s.force).all() and np.abs(s.force[:, 0]).max() > 0.05   # real forces, not NaN or zeros
    assert scanfile.read_meta(path)["format_version"] == 2


def test_format2_info_map_detect(v2):
    path = v2 / "format2_complete.h5"
    r = cli("info", path)
    assert r.returncode == 0, r.stderr
    assert "99 of 99 measured, 99 usable" in r.stdout
    r = cli("map", path)
    assert r.returncode == 0, r.stderr
    assert "Map rebuilt" in r.stdout and "1 inclusion(s)" in r.stdout
    r = cli("detect", path, "--json", "--store")
    assert r.returncode == 0, r.stderr
    assert '"stored": true' in r.stdout
    assert _raw_wrench(path).shape == (99, 6)   # a rewrite keeps the file's own layout
    for kind in ("heatmap", "path", "height"):
        png = v2 / f"{kind}.png"
        r = cli("show", path, "--kind", kind, "-o", png)
        assert r.returncode == 0, (kind, r.stderr)
        assert png.read_bytes()[:4] == b"\x89PNG"


def test_format2_resume_writes_its_own_layout(v2):
    path = v2 / "format2_interrupted.h5"
    before = maps.read_samples(path)
    assert before.done.sum() == 37
    r = cli("scan", v2 / "format2.toml", "-o", path, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert "Scan complete: 99 points (62 this run)" in r.stdout
    w = _raw_wrench(path)
    s = maps.read_samples(path)
    assert s.done.all()
    new = ~before.done
    # the points measured by the resume are in the old layout's wrench, and its journal
    np.testing.assert_array_equal(s.wrench, w)
    assert np.isfinite(w[new, :3]).all() and (np.abs(w[new, 0]) > 0).all()
    with h5py.File(path, "r") as f:
        j = f["entry/samples/journal"][...]
    assert scanfile.journal_valid(j).all()
    np.testing.assert_array_equal(j["wrench"], w)
    # the points from before are untouched
    np.testing.assert_array_equal(s.force[before.done], before.force[before.done])


def test_format3_reads_its_mechanics_as_nan_and_resumes_in_its_own_layout(tmp_path):
    """A file of the format before the mechanics fields: read, they are NaN; resumed,
    its rows stay in its own layout (no modulus dataset appears), and the points from
    before are untouched."""
    for name in ("format3_interrupted.h5", "format2.toml"):
        shutil.copy(DATA / name, tmp_path / name)
    path = tmp_path / "format3_interrupted.h5"
    before = maps.read_samples(path)
    assert before.done.sum() == 37 and np.isnan(before.modulus).all() and np.isnan(before.contact_z).all()
    r = cli("scan", tmp_path / "format2.toml", "-o", path, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert "Scan complete: 99 points (62 this run)" in r.stdout
    s = maps.read_samples(path)
    assert s.done.all() and np.isnan(s.modulus).all()
    with h5py.File(path, "r") as f:
        assert f["entry"].attrs["format_version"] == 3 and "modulus" not in f["entry/samples"]
        assert scanfile.journal_valid(f["entry/samples/journal"][...]).all()
    np.testing.assert_array_equal(s.stiffness[before.done], before.stiffness[before.done])
    assert cli("info", path).returncode == 0


def test_format4_reads_its_relaxation_as_nan_and_resumes_in_its_own_layout(tmp_path):
    """A file of the format before the relaxation fields: read, they are NaN and its
    moduli are kept; resumed, its rows stay in format 4 (no relax_time dataset appears)."""
    for name in ("format4_interrupted.h5", "format2.toml"):
        shutil.copy(DATA / name, tmp_path / name)
    path = tmp_path / "format4_interrupted.h5"
    before = maps.read_samples(path)
    assert before.done.sum() == 37 and np.isnan(before.relax_time).all() and np.isnan(before.relaxed_ratio).all()
    assert np.isfinite(before.stiffness_span[before.done]).all()
    r = cli("scan", tmp_path / "format2.toml", "-o", path, "--resume", "--no-plot")
    assert r.returncode == 0, r.stderr
    assert "Scan complete: 99 points (62 this run)" in r.stdout
    s = maps.read_samples(path)
    assert s.done.all() and np.isnan(s.relax_time).all() and np.isnan(s.relaxed_modulus).all()
    with h5py.File(path, "r") as f:
        assert f["entry"].attrs["format_version"] == 4 and "relax_time" not in f["entry/samples"]
        assert "modulus" in f["entry/samples"]
        assert scanfile.journal_valid(f["entry/samples/journal"][...]).all()
    np.testing.assert_array_equal(s.stiffness[before.done], before.stiffness[before.done])
    np.testing.assert_array_equal(s.modulus[before.done], before.modulus[before.done])


def test_unknown_format_is_one_line(tmp_path):
    path = tmp_path / "f.h5"
    shutil.copy(DATA / "format2_complete.h5", path)
    with h5py.File(path, "r+") as f:
        f["entry"].attrs["format_version"] = 9
    line = one_line_error(cli("info", path))
    assert "format 9" in line and "update palpation" in line


def test_recorder_takes_force_and_moment_or_a_wrench(tmp_path):
    path = tmp_path / "r.h5"
    scanfile.create(path, [[0.0, 0.0], [1.0, 0.0]], config_text="", program="palpation", version="t")
    with scanfile.Recorder(path, sync=False) as rec:
        rec.record(0, time=1.0, tau_free=[1, 2, 3], tau_contact=[4, 5, 6], force=[0.1, 0.2, 0.3],
                   moment=[1, 2, 3], normal_force=0.1, stiffness=0.2, flags=0)
        rec.record(1, time=2.0, tau_free=[1, 2, 3], tau_contact=[4, 5, 6], wrench=[1, 2, 3, 4, 5, 6],
                   normal_force=0.1, stiffness=0.2, flags=0)
        with pytest.raises(TypeError):
            rec.record(1, time=2.0, tau_free=[1, 2, 3], tau_contact=[4, 5, 6], wrench=[1, 2, 3, 4, 5, 6],
                       force=[1, 2, 3], normal_force=0.1, stiffness=0.2, flags=0)
    s = maps.read_samples(path)
    np.testing.assert_array_equal(s.force, [[0.1, 0.2, 0.3], [1, 2, 3]])
    np.testing.assert_array_equal(s.moment, [[1, 2, 3], [4, 5, 6]])
    with h5py.File(path, "r") as f:
        assert f["entry"].attrs["format_version"] == scanfile.FORMAT_VERSION == 5
        assert f["entry/samples/force"].attrs["units"] == "N"
        assert f["entry/samples/moment"].attrs["units"] == "N*mm"
        assert "wrench" not in f["entry/samples"]


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A format 3 scan file of the small simulated job (99 points)."""
    d = tmp_path_factory.mktemp("fresh")
    out = d / "fresh.h5"
    r = cli("scan", DATA / "format2.toml", "-o", out, "--no-plot")
    assert r.returncode == 0, r.stderr
    return out


def test_instrument_and_sample_describe_the_run(fresh):
    from palpation import config
    cfg = config.load(DATA / "format2.toml")
    inst = scanfile.read_description(fresh, "instrument")
    robot = cfg.robot.params()
    assert inst["robot"]["length"] == robot.length_mm == 50.0
    assert inst["robot"]["youngs_modulus"] == robot.youngs_modulus_mpa
    assert inst["robot"]["theta_c"] == pytest.approx(cfg.robot.theta_c_deg)
    assert inst["probe"]["theta_l"] == cfg.probe.theta_l_deg and inst["probe"]["depth"] == cfg.probe.depth_mm
    assert inst["probe"]["surface_normal"] == list(cfg.probe.surface_normal)
    assert inst["probe"]["surface"] == "search"
    assert inst["stage"]["driver"] == "sim" and inst["stage"]["firmware_version"] == "1.1h (simulated)"
    assert inst["stage"]["baudrate"] == 115200
    assert inst["stage"]["x"]["soft_limit_max"] == cfg.stage.limits_mm[0][1]
    assert inst["load_cells"]["driver"] == "sim" and inst["load_cells"]["firmware_version"] == "sim-1.0"
    smp = scanfile.read_description(fresh, "sample")
    assert smp["type"] == "simulated" and smp["size"] == [18.0, 16.0, 15.0]
    assert smp["inclusions"]["center"] == [[9.0, 8.0]] and smp["inclusions"]["diameter"] == [6.0]
    assert smp["scan_x_range"] == [4.0, 14.0]
    with h5py.File(fresh, "r") as f:
        assert f["entry/instrument"].attrs["NX_class"] == "NXinstrument"
        assert f["entry/sample"].attrs["NX_class"] == "NXsample"
        assert f["entry/instrument/stage/z"].attrs["NX_class"] == "NXpositioner"
        assert f["entry/instrument/robot/length"].attrs["units"] == "mm"
        assert f["entry/instrument/probe/theta_l"].attrs["units"] == "degree"
        assert "sim" in f["entry"]   # kept for the readers that use it
    assert scanfile.read_description(DATA / "format2_complete.h5", "instrument") is None


def _all_units(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj.attrs["units"]) if "units" in obj.attrs else None)
    return {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in out.items()}


def test_every_unit_parses_with_pint(fresh):
    import re

    import pint
    ureg = pint.UnitRegistry()
    units = _all_units(fresh)
    assert len(units) > 40 and units["entry/samples/moment"] == "N*mm"
    # pint alone reads "N; N*mm" as N^2 mm: one unit, plain symbols and operators, is asked too
    one_unit = re.compile(r"[A-Za-z]+(\^-?\d+)?([*/][A-Za-z]+(\^-?\d+)?)*")
    for name, u in units.items():
        assert one_unit.fullmatch(u), (name, u)
        ureg.parse_units(u)
    dims = {"entry/samples/force": "[force]", "entry/samples/stiffness": "[force] / [length]",
            "entry/samples/time": "[time]", "entry/instrument/robot/youngs_modulus": "[pressure]",
            "entry/map/stiffness": "[force] / [length]", "entry/instrument/probe/approach_feed": "[velocity]"}
    for name, dim in dims.items():
        assert ureg.parse_units(units[name]).dimensionality == ureg.get_dimensionality(dim), name
    assert (ureg.parse_units(units["entry/samples/moment"]).dimensionality
            == ureg.get_dimensionality("[force] * [length]"))
    bad = [u for u in _all_units(DATA / "format2_complete.h5").values() if not one_unit.fullmatch(u)]
    assert bad == ["N; N*mm"]   # what format 3 fixed


def test_silx_reads_samples_as_a_scatter_and_the_map_as_an_image(fresh):
    import warnings

    from silx.io.nxdata import NXdata
    with h5py.File(fresh, "r") as f, warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)   # silx 3 deprecates the is_* properties
        d = NXdata(f["entry/samples"])
        assert d.is_valid, d.issues
        assert d.is_scatter and d.is_x_y_value_scatter
        assert [a.name for a in d.axes] == ["/entry/samples/x", "/entry/samples/y"]
        assert d.signal.name == "/entry/samples/stiffness"
        m = NXdata(f["entry/map"])
        assert m.is_valid, m.issues
        assert m.is_image and not m.is_scatter
        assert [a.name for a in m.axes] == ["/entry/map/y", "/entry/map/x"]
        assert m.signal.shape == (len(f["entry/map/y"]), len(f["entry/map/x"]))
        # before format 3, silx saw no axes for the samples (and so no scatter)
        with h5py.File(DATA / "format2_complete.h5", "r") as old:
            assert NXdata(old["entry/samples"]).axes == [None]


# -- export --csv: one row per point ------------------------------------------------------

def _check_csv_matches(csv_path, h5_path, n_expected):
    """The CSV, read back with csv and with numpy, holds the file's finished points."""
    import csv
    rows = list(csv.DictReader(open(csv_path)))
    s = maps.read_samples(h5_path)
    done = np.nonzero(s.done)[0]
    assert len(rows) == len(done) == n_expected
    assert [int(r["index"]) for r in rows] == s.index[done].tolist() == sorted(s.index[done].tolist())
    a = np.genfromtxt(csv_path, delimiter=",", names=True, dtype=None, encoding=None)
    assert a.dtype.names[:10] == ("index", "x_mm", "y_mm", "time_s", "stiffness_n_per_mm", "normal_force_n",
                                  "surface_z_mm", "fit_rms_n", "flags", "flag_names")
    for col, field in (("x_mm", "x"), ("y_mm", "y"), ("time_s", "time"), ("stiffness_n_per_mm", "stiffness"),
                       ("normal_force_n", "normal_force"), ("surface_z_mm", "surface_z"), ("fit_rms_n", "fit_rms")):
        np.testing.assert_array_equal(a[col], getattr(s, field)[done], err_msg=col)
    np.testing.assert_array_equal(a["flags"], s.flags[done])
    for k, c in enumerate("xyz"):
        np.testing.assert_array_equal(a[f"f{c}_n"], s.force[done, k])
        np.testing.assert_array_equal(a[f"m{c}_nmm"], s.moment[done, k])
        np.testing.assert_array_equal(a[f"tau_free_{k + 1}_n"], s.tau_free[done, k])
        np.testing.assert_array_equal(a[f"tau_contact_{k + 1}_n"], s.tau_contact[done, k])
    for col, field in (("modulus_kpa", "modulus"), ("modulus_std_kpa", "modulus_std"), ("contact_z_mm", "contact_z"),
                       ("stiffness_span_mm", "stiffness_span"), ("relax_time_s", "relax_time"),
                       ("relax_time_std_s", "relax_time_std"), ("relaxed_ratio", "relaxed_ratio"),
                       ("relaxed_modulus_kpa", "relaxed_modulus")):
        np.testing.assert_array_equal(a[col], getattr(s, field)[done], err_msg=col)
    for r, fl in zip(rows, s.flags[done]):
        names = r["flag_names"].split("|")
        assert names[0] == "measured" and all(
            (name in names) == bool(fl & bit) for bit, name in scanfile.FLAG_NAMES.items())
    return a


def test_export_csv_of_a_scan(fresh, tmp_path):
    out = tmp_path / "points.csv"
    r = cli("export", fresh, "--csv", out)
    assert r.returncode == 0, r.stderr
    assert "Wrote 99 rows, one per probed point" in r.stdout
    a = _check_csv_matches(out, fresh, 99)
    assert np.isfinite(a["fx_n"]).all() and (a["fx_n"] != 0).all()
    # not over an existing file without --force; with it, the file is replaced whole
    out.write_text("keep me\n")
    line = one_line_error(cli("export", fresh, "--csv", out))
    assert str(out) in line and "--force" in line and out.read_text() == "keep me\n"
    assert cli("export", fresh, "--csv", out, "--force").returncode == 0
    _check_csv_matches(out, fresh, 99)
    assert not list(tmp_path.glob(".*.tmp"))
    # never over the scan file or another HDF5 file
    other = tmp_path / "other.h5"   # a copy: a test never writes into the repository, even when it fails
    shutil.copy(DATA / "format2_complete.h5", other)
    assert "HDF5" in one_line_error(cli("export", fresh, "--csv", other, "--force"))
    assert (DATA / "format2_complete.h5").read_bytes() == other.read_bytes()


def test_export_takes_exactly_one_output(fresh, tmp_path):
    assert "one of -o OUT.csv" in one_line_error(cli("export", fresh))
    line = one_line_error(cli("export", fresh, "-o", tmp_path / "a.csv", "--csv", tmp_path / "b.csv"))
    assert "not both" in line and not (tmp_path / "a.csv").exists() and not (tmp_path / "b.csv").exists()
    assert "--csv is empty" in one_line_error(cli("export", fresh, "--csv", ""))
    r = cli("export", fresh, "-o", tmp_path / "ramps.csv")     # the force-depth records, as before
    assert r.returncode == 0, r.stderr
    assert "Wrote 495 rows of force-depth records" in r.stdout


def test_export_csv_of_a_format2_file_and_of_a_running_scan(v2, tmp_path):
    out = tmp_path / "old.csv"
    assert cli("export", v2 / "format2_complete.h5", "--csv", out).returncode == 0
    a = _check_csv_matches(out, v2 / "format2_complete.h5", 99)
    w = _raw_wrench(v2 / "format2_complete.h5")
    np.testing.assert_array_equal(np.column_stack([a[c] for c in ("fx_n", "fy_n", "fz_n", "mx_nmm", "my_nmm",
                                                                   "mz_nmm")]), w)
    # a file a scan is writing: read only, its finished points so far
    path = v2 / "format2_interrupted.h5"
    before = path.read_bytes()
    with scanfile.WriterLock(path, "palpation scan"):
        r = cli("export", path, "--csv", tmp_path / "running.csv")
    assert r.returncode == 0, r.stderr
    _check_csv_matches(tmp_path / "running.csv", path, 37)
    assert path.read_bytes() == before


def test_an_imported_file_exports_and_describes_its_source(tmp_path):
    from tests.test_import import _ramp_csv
    src = _ramp_csv(tmp_path)
    h5 = tmp_path / "imp.h5"
    r = cli("import", "probing", src, "-o", h5, "--no-plot")
    assert r.returncode == 0, r.stderr
    assert cli("export", h5, "--csv", tmp_path / "imp.csv").returncode == 0
    a = _check_csv_matches(tmp_path / "imp.csv", h5, 9)
    assert np.isnan(a["mx_nmm"]).all() and np.isnan(a["tau_free_1_n"]).all()   # not recorded by the other robot
    np.testing.assert_allclose(a["stiffness_n_per_mm"], 0.3, rtol=0.05)
    inst = scanfile.read_description(h5, "instrument")
    assert "p.csv" in inst["description"] and "robot" not in inst
    smp = scanfile.read_description(h5, "sample")
    assert smp["type"] == "imported" and smp["u_range"][1] - smp["u_range"][0] == pytest.approx(6.0, abs=0.1)


# -- map -o NEW.h5 ------------------------------------------------------------------------------

def test_map_to_a_new_file_leaves_the_scan_file_alone(v2):
    src = v2 / "format2_complete.h5"
    before = src.read_bytes()
    new = v2 / "remapped.h5"
    r = cli("map", src, "-o", new, "--spacing-mm", "0.5")
    assert r.returncode == 0, r.stderr
    assert "-> " + str(new) in r.stdout and f"Map picture: {v2 / 'remapped.png'}" in r.stdout
    assert src.read_bytes() == before
    assert maps.load(src).stiffness.shape == (81, 101)            # the original's 0.1 mm map
    m = maps.load(new)
    assert m.spacing_mm == 0.5 and m.stiffness.shape == (17, 21) and len(m.inclusions) == 1
    np.testing.assert_array_equal(maps.read_samples(new).force, maps.read_samples(src).force)
    assert scanfile.read_meta(new)["status"] == "complete"
    png = v2 / "remapped.png"
    assert png.read_bytes()[:4] == b"\x89PNG"
    # an existing NEW.h5 only with --force; then the picture is drawn anew too
    old_png = png.read_bytes()
    line = one_line_error(cli("map", src, "-o", new))
    assert str(new) in line and "--force" in line
    assert maps.load(new).spacing_mm == 0.5
    r = cli("map", src, "-o", new, "--force")
    assert r.returncode == 0, r.stderr
    assert maps.load(new).spacing_mm == pytest.approx(0.1) and png.read_bytes() != old_png
    assert src.read_bytes() == before
    assert "is the scan file itself" in one_line_error(cli("map", src, "-o", src))
    assert "--force is for -o" in one_line_error(cli("map", src, "--force"))
    assert src.read_bytes() == before
