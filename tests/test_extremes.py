"""Extremes of valid syntax (issue 24): every number a user can type (config keys, CLI
flags, CSV cells), at finite but absurd values, ends in a result or in exactly one line
``palpation: error: ...`` (exit 1 or 2), never an internal error or a traceback, and
changes no file the command does not write.

The property tests draw from hypothesis strategies, derandomized (the same examples on
every run); the example tests below them pin each case the issue names."""
from __future__ import annotations

import hashlib
import math
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from maps import probing
from palpation import config
from tests.helpers import PROGRESS, cli, one_line_error

HEADER = ",".join(probing.COLUMNS)

#: every example the same on every run, no deadline (a command's first call imports
#: matplotlib), and a module fixture shared across examples (it is only read)
PROPERTY = dict(deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])

#: finite extremes, as the text a user types (TOML accepts each of these bare)
FLOATS = ("0.0", "-0.0", "1e-320", "-1e-320", "1e-300", "1e308", "-1e308", "1.7976931348623157e308", "1e300",
          "-1e300", "1e-9", "1e9", "-1.0", "0.5", "1.0", "90.0", "nan", "inf", "-inf")
INTS = ("0", "-1", "1", "2", "-9223372036854775808", "9223372036854775807", "9223372036854775808",
        "100000000000", "1000000000000000000000000000000", "-100000000000")
#: the same as command-line text (argparse reads "1e400" as inf, and floats for ints too)
FLAG_VALUES = FLOATS + ("1e400", "-1e400", "99999999999999999999", "3", "-5", "0x10", "")


def _snapshot(folder: Path) -> dict:
    """{relative path: sha256} of every file under ``folder``."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def assert_clean(r, *, writes=()):
    """A command's result: exit 0, or exactly one ``palpation: error:`` line with exit 1 or
    2; never an internal error, a traceback or a floating-point warning."""
    assert "Traceback" not in r.stderr, r.stderr
    assert "internal error" not in r.stderr, r.stderr
    assert "encountered in" not in r.stderr, r.stderr     # numpy's overflow / invalid-value warnings
    if r.returncode == 0:
        assert "palpation: error" not in r.stderr, r.stderr
        return
    assert r.returncode in (1, 2), (r.returncode, r.stderr)
    lines = [ln for ln in r.stderr.strip().splitlines() if not ln.startswith(PROGRESS)]
    errors = [ln for ln in lines if ln.startswith("palpation: error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], r.stderr


def assert_unchanged(before: dict, folder: Path, *, may_write=()):
    """No file of ``before`` changed or vanished, and only ``may_write`` appeared."""
    after = _snapshot(folder)
    for name, digest in before.items():
        if name in may_write:
            continue
        assert after.get(name) == digest, f"{name} changed or vanished"
    new = set(after) - set(before) - set(may_write)
    assert not new, f"files appeared: {sorted(new)}"


# -- configs -----------------------------------------------------------------------------

#: a small, cheap job: 9 points, so that a dry run that gets through prices quickly
BASE = {"scan": {"x_mm": "[0.0, 2.0]", "y_mm": "[0.0, 2.0]"}, "sim.phantom": {"size_mm": "[6.0, 6.0, 6.0]"}}

_KEYS = [(table, k, config._kind(f), f.metadata["choices"]) for table, _, cls in config.SECTIONS
         for k, f in config.keys_of(cls).items()]


def _value(kind, choices):
    """A strategy of TOML value texts for a key of ``kind``."""
    num = st.sampled_from(FLOATS)
    if kind == "float":
        return st.one_of(num, st.sampled_from(INTS))
    if kind == "int":
        return st.one_of(st.sampled_from(INTS), num)
    if kind == "vec2":
        return st.lists(num, min_size=2, max_size=2).map(lambda v: f"[{', '.join(v)}]")
    if kind == "vec3":
        return st.lists(num, min_size=3, max_size=3).map(lambda v: f"[{', '.join(v)}]")
    if kind == "limits":
        pair = st.lists(num, min_size=2, max_size=2).map(lambda v: f"[{', '.join(v)}]")
        return st.lists(pair, min_size=3, max_size=3).map(lambda v: f"[{', '.join(v)}]")
    if choices:
        return st.sampled_from([f'"{c}"' for c in choices] + ['""', '"x" '])
    return st.sampled_from(['""', '"socket://localhost:1"', '"' + "y" * 300 + '"'])


@st.composite
def configs(draw):
    """TOML text: the small job with one to three keys of the schema set to extremes (an
    inclusion with extreme numbers at times)."""
    tables = {t: dict(v) for t, v in BASE.items()}
    ball = draw(st.booleans())
    if not ball:
        tables["sim.phantom"]["inclusions"] = "[]"
    for table, k, kind, choices in draw(st.lists(st.sampled_from(_KEYS), min_size=1, max_size=3,
                                                 unique_by=lambda e: (e[0], e[1]))):
        tables.setdefault(table, {})[k] = draw(_value(kind, choices))
    text = "\n".join(f"[{t}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()) for t, kv in tables.items())
    if ball:
        num = st.sampled_from(FLOATS + ("3.0", "1.0"))
        text += (f"\n[[sim.phantom.inclusions]]\ncenter_mm = [{draw(num)}, {draw(num)}]\n"
                 f"diameter_mm = {draw(num)}\ndepth_mm = {draw(num)}\n")
    return text


@settings(max_examples=60, **PROPERTY)
@given(text=configs())
def test_a_config_of_extremes_is_a_dry_run_or_one_line(text):
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "job.toml").write_text(text)
        before = _snapshot(d)
        r = cli("scan", "--dry-run", d / "job.toml", cwd=d)
        assert_clean(r)
        assert_unchanged(before, d)


def _toml(extra: str) -> str:
    """The cheap job (BASE, no ball) with ``extra``'s "[table]" and "key = value" lines
    added to or replacing its keys."""
    tables = {t: dict(kv) for t, kv in BASE.items()}
    tables["sim.phantom"]["inclusions"] = "[]"
    table = None
    for line in extra.splitlines():
        if line.startswith("["):
            table = line.strip("[] ")
        elif "=" in line:
            k, v = (x.strip() for x in line.split("=", 1))
            tables.setdefault(table, {})[k] = v
    return "\n".join(f"[{t}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()) for t, kv in tables.items())


def _dry_run(tmp_path, extra, name="job.toml"):
    p = tmp_path / name
    p.write_text(_toml(extra))
    return cli("scan", "--dry-run", p)


@pytest.mark.parametrize("extra, needle", [
    ("[robot]\ntube_outer_mm = 1e300\n", "[robot] tube_outer_mm must be > 0 and <= 100 (got 1e+300)"),
    ("[sim.phantom]\nspikes = 100000000000\n",
     "[sim.phantom] spikes must be an integer from 0 to 10,000 (got 100000000000)"),
    ("[map]\nspacing_mm = 1e-300\n", "[map] spacing_mm must be >= 1e-06 and <= 100 (got 1e-300)"),
    ("[scan]\nx_mm = [0.0, 1e308]\n", "[scan] x_mm must be [low, high] within +/-10000 mm (got [0.0, 1e+308])"),
    ("[scan]\nsurface_z_mm = 1e308\n", "[scan] surface_z_mm must be >= -10000 and <= 10000 (got 1e+308)"),
    ("[stage]\npoll_s = 1e-9\n", "[stage] poll_s must be >= 0.001 and <= 0.05 (got 1e-09)"),
    ("[sample]\nthickness_mm = 1e-320\n", "[sample] thickness_mm must be 0 (not given) or >= 0.01 and <= 1000"),
    ("[stage]\nbaudrate = 0\n", "[stage] baudrate must be an integer from 1 to 10,000,000 (got 0)"),
    ("[sim.faults]\nalarm_after_moves = -5\n", "[sim.faults] alarm_after_moves must be an integer from -1 to"),
    ("[sim]\nseed = 100000000000000000000\n", "[sim] seed must be an integer from 0 to 9,223,372,036,854,775,807"),
    ("[probe]\ndelta_deg = 1e308\n", "[probe] delta_deg must be >= -360 and <= 360 (got 1e+308)"),
    ("[sim.phantom]\nsize_mm = [1e-300, 6.0, 6.0]\n",
     "[sim.phantom] size_mm must be three numbers, each >= 0.1 and <= 10000 (got [1e-300, 6.0, 6.0])"),
    ("[probe]\nsurface_normal = [0.0, -0.0, 0.0]\n", "[probe] surface_normal is the zero vector"),
])
def test_absurd_config_numbers_are_one_line_naming_the_key_value_and_range(tmp_path, extra, needle):
    line = one_line_error(_dry_run(tmp_path, extra))
    assert needle in line, line


def test_every_number_of_the_schema_has_a_finite_range():
    """The property the ranges give: no numeric key takes 1e308 or -1e308 (or a 31-digit
    integer); directions take any finite non-zero vector (they are normalised safely)."""
    for table, _, cls in config.SECTIONS:
        for k, f in config.keys_of(cls).items():
            kind, check = config._kind(f), f.metadata["check"]
            if kind in ("float", "int"):
                big = 10 ** 30 if kind == "int" else 1e308
                assert check is not None and check(big) and check(-big), (table, k)
            elif kind in ("vec2", "vec3") and "surface" not in k and k != "stage_x":
                assert check is not None and check((1e308,) * (2 if kind == "vec2" else 3)), (table, k)
            elif kind == "limits":
                assert check((( -1e308, 0.0), (0.0, 1.0), (0.0, 1.0))), (table, k)
    for k, (kind, _, check) in config.INCLUSION_DOCS.items():
        assert check((1e308, 0.0) if kind == "vec2" else 1e308), k


@pytest.mark.parametrize("normal", ["[1e-320, 0.0, 0.0]", "[1e308, 0.0, 0.0]"])
def test_a_tiny_or_huge_normal_is_the_direction_it_points(tmp_path, normal):
    same = _dry_run(tmp_path, "[probe]\nsurface_normal = [1.0, 0.0, 0.0]\n", "unit.toml")
    r = _dry_run(tmp_path, f"[probe]\nsurface_normal = {normal}\n")
    assert same.returncode == 0 and r.returncode == 0 and r.stderr == "", r.stderr
    assert r.stdout == same.stdout
    both = _dry_run(tmp_path, "[probe]\nsurface_normal = [1e308, 1e308, 0.0]\nsurface_tangent = [0.0, 0.0, 1e308]\n")
    assert both.returncode == 0 and both.stderr == "", both.stderr
    parallel = _dry_run(tmp_path, "[probe]\nsurface_normal = [1e-320, 0.0, 0.0]\nsurface_tangent = [1e308, 0.0, 0.0]\n")
    assert "[probe] surface_tangent [1e+308, 0.0, 0.0] is parallel to surface_normal" in one_line_error(parallel)


def test_a_tiny_or_huge_normal_flag_is_the_direction_it_points():
    unit = cli("analyze", "--theta-l", "60", "--delta", "0", "--normal=1,1,0", "--json")
    for v in ("1e308,1e308,0", "1e-320,1e-320,0"):
        r = cli("analyze", "--theta-l", "60", "--delta", "0", f"--normal={v}", "--json")
        assert r.returncode == 0 and r.stderr == "", r.stderr
        assert r.stdout == unit.stdout


# -- probing CSVs ------------------------------------------------------------------------

def _ramp_rows(points=9, steps=13):
    """A tiny level record (as tests.test_import's): ``points`` points 3 mm apart, each
    from 0.2 mm above contact to 1 mm deep, rows of cell texts."""
    rng = np.random.default_rng(5)
    rows = []
    side = math.ceil(math.sqrt(points))
    for i in range(points):
        x, y = 3.0 * (i % side), 3.0 * (i // side)
        for d in np.arange(0, 0.1 * steps - 1e-9, 0.1):
            f = 0.3 * max(0.0, d - 0.2) + rng.normal(0, 0.001)
            rows.append([f"p{i}", repr(x), repr(y), f"{5.0 - d:.4f}", "0", "0", "1", "0", "0", f"{f:.6f}"])
    return rows


CELLS = FLOATS + ("1e400", "1e305", "-1e305", "", "x", "1_0", "0x10")


@st.composite
def probing_csvs(draw):
    """A probing CSV's text: the tiny record with a column scaled or shifted by an extreme
    factor, or single cells set to extremes."""
    rows = _ramp_rows()
    col = st.integers(1, len(probing.COLUMNS) - 1)
    for _ in range(draw(st.integers(0, 2))):   # whole columns: every point scaled alike
        c = draw(col)
        how = draw(st.sampled_from(("scale", "shift")))
        by = float(draw(st.sampled_from(("1e305", "1e300", "1e-300", "1e-320", "-1e300", "1e6", "1e-6"))))
        for r in rows:
            v = float(r[c])
            r[c] = repr(v * by if how == "scale" else v + by)
    for _ in range(draw(st.integers(0, 3))):   # single cells
        r = draw(st.integers(0, len(rows) - 1))
        rows[r][draw(col)] = draw(st.sampled_from(CELLS))
    if draw(st.booleans()):   # the first point's id, on each of its rows
        pid = draw(st.sampled_from(("p0" * 128, "q" * 257, "é", "a,b", "", " ")))
        for r in rows:
            r[0] = pid if r[0] == "p0" else r[0]
    lines = [HEADER] + [",".join(f'"{c}"' if "," in c else c for c in r) for r in rows]
    return "\n".join(lines) + "\n"


@settings(max_examples=30, **PROPERTY)
@given(text=probing_csvs())
def test_a_probing_csv_of_extremes_imports_or_is_one_line(text):
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        (d / "p.csv").write_text(text)
        before = _snapshot(d)
        r = cli("import", "probing", d / "p.csv", "-o", d / "p.h5", "--no-plot", cwd=d)
        assert_clean(r)
        assert_unchanged(before, d, may_write=("p.h5",) if r.returncode == 0 else ())


# -- command lines -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    """A small imported scan file (9 points) and a photo, for the commands that read one."""
    import matplotlib.pyplot as plt
    d = tmp_path_factory.mktemp("imported")
    (d / "p.csv").write_text("\n".join([HEADER] + [",".join(r) for r in _ramp_rows(16)]) + "\n")
    r = cli("import", "probing", d / "p.csv", "-o", d / "s.h5", "--no-plot")
    assert r.returncode == 0, r.stderr
    plt.imsave(d / "photo.png", np.zeros((8, 8, 3)))
    return d


def _flag(name):
    return st.sampled_from(FLAG_VALUES).map(lambda v: f"{name}={v}")


def _vector(name, n):
    return st.lists(st.sampled_from(FLOATS + ("1e400",)), min_size=n, max_size=n).map(
        lambda v: f"{name}={','.join(v)}")


@st.composite
def command_lines(draw):
    """(argv with {d} for the work folder, files it may write)."""
    kind = draw(st.sampled_from(("analyze", "import", "show", "map", "detect", "watch", "kinematics", "forces",
                                 "loadcells")))
    if kind == "analyze":
        argv = ["analyze", draw(_flag("--theta-l")), draw(_flag("--delta"))]
        argv += draw(st.lists(st.one_of(_flag("--length-mm"), _vector("--normal", 3)), max_size=2))
        return argv, ()
    if kind == "import":
        argv = ["import", "probing", "{d}/p.csv", "-o", "{d}/new.h5", "--no-plot"]
        argv += draw(st.lists(st.one_of(_flag("--min-contact-steps"), _flag("--tip-radius-mm"), _flag("--poisson")),
                              min_size=1, max_size=2))
        return argv, ("new.h5",)
    if kind == "show":
        return (["show", "{d}/s.h5", "--kind", "overlay", "--photo", "{d}/photo.png", "-o", "{d}/o.png",
                 draw(_vector("--photo-extent-mm", 4))], ("o.png",))
    if kind == "map":
        return ["map", "{d}/s.h5", "-o", "{d}/m.h5", draw(_flag("--spacing-mm"))], ("m.h5", "m.png")
    if kind == "detect":
        flags = draw(st.lists(st.one_of(_flag("--threshold-sigma"), _flag("--min-diameter-mm")), min_size=1,
                              max_size=2))
        return ["detect", "{d}/s.h5", *flags], ("s.h5",)
    if kind == "watch":
        return ["watch", "{d}/s.h5", "--no-window", "-o", "{d}/w.png", draw(_flag("--interval"))], ("w.png",)
    if kind == "kinematics":
        rows = draw(st.lists(st.tuples(st.sampled_from(FLOATS + ("30.0", "45.0")),
                                       st.sampled_from(FLOATS + ("30.0", "45.0"))), min_size=3, max_size=5))
        return (["calibrate", "kinematics", "{d}/k.csv", "--json"],
                ("desired_deg,actual_deg\n" + "".join(f"{a},{b}\n" for a, b in rows),))
    if kind == "forces":
        head = "theta_l_deg,delta_deg,fx_n,fy_n,fz_n,tau1_n,tau2_n,tau3_n\n"
        rows = draw(st.lists(st.lists(st.sampled_from(FLOATS + ("60.0", "0.1")), min_size=8, max_size=8),
                             min_size=1, max_size=3))
        return (["calibrate", "forces", "{d}/f.csv", "--json"],
                (head + "".join(",".join(r) + "\n" for r in rows),))
    return ["calibrate", "loadcells", "--yes", draw(_flag("--mass-g"))], ()


@settings(max_examples=60, **PROPERTY)
@given(line=command_lines())
def test_a_command_line_of_extremes_is_a_result_or_one_line(imported, line):
    import shutil
    argv, extra = line
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        for f in ("p.csv", "s.h5", "photo.png"):
            shutil.copy(imported / f, d / f)
        writes = extra
        if argv[:2] == ["calibrate", "kinematics"]:
            (d / "k.csv").write_text(extra[0])
            writes = ()
        elif argv[:2] == ["calibrate", "forces"]:
            (d / "f.csv").write_text(extra[0])
            writes = ()
        before = _snapshot(d)
        r = cli(*[a.format(d=d) for a in argv], cwd=d, timeout=60)
        assert_clean(r)
        assert_unchanged(before, d, may_write=writes if r.returncode == 0 else ())


# -- the cases the issue names -----------------------------------------------------------

def _record(tmp_path, rows, name="p.csv"):
    p = tmp_path / name
    p.write_text("\n".join([HEADER] + [",".join(r) for r in rows]) + "\n")
    return p


@pytest.mark.parametrize("col, by, needle", [
    (9, 1e305, "line 2, column 'fz_n': -8.02e+301 is beyond +/-10000 N"),   # KeyError / OverflowError before
    (1, 1e300, "line 15, column 'x_mm': 3e+300 is beyond +/-10000 mm"),     # a raw scipy message before
])
def test_absurd_csv_magnitudes_are_one_line_naming_the_file_row_and_column(tmp_path, col, by, needle):
    rows = _ramp_rows()
    for r in rows:
        r[col] = repr(float(r[col]) * by)
    src = _record(tmp_path, rows)
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "o.h5", "--no-plot"))
    assert str(src) in line and needle in line, line
    assert not (tmp_path / "o.h5").exists()


def test_a_point_of_too_many_steps_is_refused_before_it_is_allocated(tmp_path):
    # one point of 200,000 depth steps (12 MB) made 5.4 GiB of dense arrays before
    rows = _ramp_rows(4)
    deep = [["deep", "20.0", "20.0", f"{5.0 - 1e-5 * j:.5f}", "0", "0", "1", "0", "0", "0.0"] for j in range(10_001)]
    src = _record(tmp_path, rows + deep)
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "o.h5", "--no-plot"))
    assert f"line {len(rows) + 10_002}: point 'deep' has more than 10,000 depth steps, the limit of a point" in line
    assert f"(its rows began on line {len(rows) + 2})" in line


def test_points_times_steps_are_capped_before_the_dense_arrays(tmp_path, monkeypatch):
    monkeypatch.setattr(probing, "MAX_CELLS", 100)   # the same check as at 2,000,000, on a tiny record
    src = _record(tmp_path, _ramp_rows())
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "o.h5", "--no-plot"))
    assert "9 points x 13 steps (point 'p0', line 2, has the longest ramp) = 117 force-depth cells, over the " \
           "limit of 100" in line, line


def test_a_long_point_id_is_refused_naming_the_row(tmp_path):
    # a 130,000-character id made a 477 MB file in 4 min (fixed-width strings) before
    rows = _ramp_rows()
    for r in rows[13:26]:
        r[0] = "x" * 130_000
    line = one_line_error(cli("import", "probing", _record(tmp_path, rows), "-o", tmp_path / "o.h5", "--no-plot"))
    assert "line 15, column 'point': an id of 130,000 characters, over the limit of 256" in line, line
    ok = _ramp_rows()
    for r in ok[13:26]:
        r[0] = "y" * 256
    assert cli("import", "probing", _record(tmp_path, ok, "ok.csv"), "-o", tmp_path / "ok.h5",
               "--no-plot").returncode == 0


def test_a_sliding_record_of_absurd_magnitudes_is_one_line(tmp_path):
    head = "t_s,x_mm,y_mm,z_mm,fx_n,fy_n,fz_n,nx,ny,nz\n"
    body = "".join(f"{0.01 * i},{0.1 * i},0,0,0,0,{1e305 if i == 3 else 0.0},0,0,1\n" for i in range(20))
    (tmp_path / "s.csv").write_text(head + body)
    line = one_line_error(cli("import", "sliding", tmp_path / "s.csv", "-o", tmp_path / "s.h5", "--no-plot"))
    assert "s.csv:5: column fz_n: 1e+305 is beyond +/-10000 N" in line, line


def test_a_photo_extent_of_extremes_is_one_line(imported, tmp_path):
    # 1e308 - -1e308 overflowed matplotlib's aspect before (an internal error)
    line = one_line_error(cli("show", imported / "s.h5", "--kind", "overlay", "--photo", imported / "photo.png",
                              "--photo-extent-mm", "-1e308,1e308,0,20", "-o", tmp_path / "o.png"))
    assert "--photo-extent-mm must be X0,X1,Y0,Y1 within +/-10000 mm, got -1e+308,1e+308,0,20" in line
    assert not (tmp_path / "o.png").exists()


def test_calibrate_kinematics_of_one_angle_or_a_non_utf8_byte_is_one_line(tmp_path):
    (tmp_path / "k.csv").write_text("desired_deg,actual_deg\n" + "30,30\n" * 4)   # LinAlgError before
    line = one_line_error(cli("calibrate", "kinematics", tmp_path / "k.csv"))
    assert "k.csv: every actual_deg is 30: the fit of kappa needs at least two different actual angles" in line
    (tmp_path / "b.csv").write_bytes(b"desired_deg,actual_deg\n10,9\n20,19\xff\n30,29\n")
    line = one_line_error(cli("calibrate", "kinematics", tmp_path / "b.csv"))
    assert "b.csv: is not UTF-8 text (byte 33); re-save it as UTF-8 CSV" in line
    (tmp_path / "h.csv").write_text("desired_deg,actual_deg\n10,1e308\n20,19\n30,29\n")
    line = one_line_error(cli("calibrate", "kinematics", tmp_path / "h.csv"))
    assert "h.csv: row 2, column actual_deg: must be within +/-360 (got 1e+308)" in line


def test_calibrate_forces_on_the_straight_robot_is_one_line(tmp_path):
    (tmp_path / "f.csv").write_text("theta_l_deg,delta_deg,fx_n,fy_n,fz_n,tau1_n,tau2_n,tau3_n\n"
                                    "90,0,0.1,0,0,1,1,1\n90,0,0,0.1,0,1,1,1\n")   # InsensibleError before
    line = one_line_error(cli("calibrate", "forces", tmp_path / "f.csv"))
    assert "f.csv: the contact force cannot be sensed at theta_L = 90.000 deg" in line
    assert "use configurations with theta_l_deg in (0, 90)" in line


@pytest.mark.parametrize("argv", [["calibrate", "kinematics", "{d}/k.csv"], ["calibrate", "forces", "--sim"]])
def test_a_bad_plot_path_is_refused_before_any_work(tmp_path, monkeypatch, argv):
    from palpation import calibrate
    (tmp_path / "k.csv").write_text("desired_deg,actual_deg\n10,9\n20,19\n30,29\n40,39\n")

    def never(*a, **k):
        raise AssertionError("the work began before the picture's path was checked")
    monkeypatch.setattr(calibrate, "fit_kinematics", never)
    monkeypatch.setattr(calibrate, "simulate_experiment_one", never)
    for plot, needle in (("nodir/x.png", "nodir does not exist"), ("x.txt", "a picture needs one of the extensions")):
        line = one_line_error(cli(*[a.format(d=tmp_path) for a in argv], "--plot", tmp_path / plot))
        assert needle in line, line


@pytest.mark.parametrize("argv, needle", [
    (["analyze", "--theta-l", "60", "--delta", "1e308"], "--delta must be within +/-360 degrees, got 1e+308"),
    (["analyze", "--theta-l", "60", "--delta", "0", "--length-mm", "1e308"],
     "--length-mm must be a length in mm, > 0 and <= 1000, got 1e+308"),
    (["calibrate", "forces", "--sim", "--seed", "-1"], "--seed must be an integer from 0 to 9,223,372,036,854,775,807"),
])
def test_absurd_flags_are_one_line(argv, needle):
    line = one_line_error(cli(*argv))
    assert needle in line, line
