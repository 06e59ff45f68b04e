"""The scan file's layout: format 3 (force and moment, the instrument and the sample
described) and files of format 2 (one (n, 6) wrench), which still read, resume, map,
detect and export. The format 2 files in tests/data were written by the palpation
version before format 3 (see tests/data/README.md)."""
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
    r = cli("detect", path, "--json")
    assert r.returncode == 0, r.stderr
    assert '"stored": true' in r.stdout
    assert _raw_wrench(path).shape == (99, 6)   # a rewrite keeps the file's own layout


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
        assert f["entry"].attrs["format_version"] == scanfile.FORMAT_VERSION == 3
        assert f["entry/samples/force"].attrs["units"] == "N"
        assert f["entry/samples/moment"].attrs["units"] == "N*mm"
        assert "wrench" not in f["entry/samples"]
