"""map / detect / show / info on real scan files, the progress bar, and a scan that
cannot reach its hardware."""
import io
import json

import h5py
import numpy as np
import pytest

import maps
from palpation.run import Progress
from tests.helpers import cli, one_line_error, small_config


def test_detect_json_has_the_design_fields_and_a_score(scanned):
    d = json.loads(cli("detect", scanned, "--json").stdout)
    assert {"background_n_per_mm", "inclusions", "score"} <= set(d)
    (inc,) = d["inclusions"]
    assert {"center_mm", "diameter_mm", "peak_n_per_mm", "contrast", "area_mm2"} <= set(inc)
    assert np.hypot(inc["center_mm"][0] - 12, inc["center_mm"][1] - 9) < 0.5
    assert d["score"]["recall"] == 1.0 and d["score"]["precision"] == 1.0


def test_map_rebuild_with_another_spacing(tmp_path, scanned):
    f = tmp_path / "copy.h5"
    f.write_bytes(scanned.read_bytes())
    r = cli("map", f, "--spacing-mm", "0.5")
    assert r.returncode == 0, r.stderr
    m = maps.load(f)
    assert m.spacing_mm == pytest.approx(0.5) and m.stiffness.shape == (21, 33)
    assert maps.read_meta(f)["status"] == "complete"
    assert "--spacing-mm must be a positive" in one_line_error(cli("map", f, "--spacing-mm", "0"))


@pytest.mark.parametrize("kind", ["surface", "heatmap", "path"])
def test_show_writes_each_kind(tmp_path, scanned, kind):
    out = tmp_path / f"{kind}.png"
    r = cli("show", scanned, "--kind", kind, "-o", out)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20000


def test_info_summarises(scanned):
    r = cli("info", scanned)
    assert "status:     complete" in r.stdout and "187 of 187 measured" in r.stdout
    assert "inclusions: 1" in r.stdout and "simulation: phantom" in r.stdout


def test_map_of_an_interrupted_scan_is_built_from_samples(tmp_path):
    cfg = small_config(tmp_path, extra="\n[sim.faults]\nalarm_after_moves = 240\n")
    out = tmp_path / "part.h5"
    assert cli("scan", cfg, "-o", out, "--no-plot").returncode == 1
    m = maps.load(out)
    assert m.metadata["map_source"] == "samples"
    assert np.isnan(m.stiffness).any() and np.isfinite(m.stiffness).any()   # NaN where unmeasured
    with h5py.File(out, "r") as f:
        assert "map" not in f["entry"]


def test_progress_bar_on_a_terminal_lines_elsewhere():
    class Tty(io.StringIO):
        def isatty(self):
            return True
    s = Tty()
    p = Progress(100, 10, s)
    p.update(50, 0.25)
    p.close()
    out = s.getvalue()
    assert "50/100" in out and "pt/s" in out and "ETA" in out and "k = 0.250 N/mm" in out
    assert "\r" in out   # redrawn in place
    log = io.StringIO()
    q = Progress(100, 0, log)
    q.update(50, 0.25)
    q.update(51, 0.25)   # the same tenth, within 30 s: no line
    q.close()
    assert log.getvalue().startswith("progress: 50/100 points (50 %)") and log.getvalue().count("\n") == 1
    assert "\r" not in log.getvalue()


def test_scan_without_its_hardware_writes_nothing(tmp_path):
    cfg = tmp_path / "hw.toml"
    cfg.write_text('[stage]\ndriver = "grbl"\nport = "/dev/no-such-port"\n[loadcells]\ndriver = "lc3"\n'
                   'port = "/dev/no-such-lc3"\n')
    out = tmp_path / "never.h5"
    line = one_line_error(cli("scan", cfg, "-o", out), code=1)
    assert "cannot start the scan, nothing was written" in line and "/dev/no-such-port" in line
    assert not out.exists()


def test_a_stored_config_that_does_not_load_stops_map_and_detect_and_is_a_warning_to_show(scanned, tmp_path):
    import shutil

    from maps import scanfile
    f = tmp_path / "odd.h5"
    shutil.copy(scanned, f)
    scanfile.rewrite(f, lambda h: scanfile._put_str(h["entry"], "config", "[scan]\nstep_mm = \"one\"\n"))
    before = f.read_bytes()
    for args in (("map", f), ("detect", f)):
        line = one_line_error(cli(*args))
        assert "step_mm" in line and "the file's stored config" in line, line
    assert f.read_bytes() == before                     # nothing was rebuilt with the defaults
    # with a config given, detect runs
    assert cli("detect", f, "--config", small_config(tmp_path)).returncode == 0
    r = cli("show", f, "--kind", "heatmap", "-o", tmp_path / "odd.png")
    assert r.returncode == 0 and "warning:" in r.stderr and "drawing with the defaults" in r.stderr


def test_show_overlay_on_a_photo_and_its_errors(tmp_path, scanned):
    import matplotlib.image as mpimg
    photo = tmp_path / "strip.png"
    mpimg.imsave(photo, np.full((30, 60, 3), 0.8))
    out = tmp_path / "o.png"
    r = cli("show", scanned, "--kind", "overlay", "--photo", photo, "--photo-extent-mm", "-2,30,-1,20", "-o", out)
    assert r.returncode == 0, r.stderr
    assert out.read_bytes()[:4] == b"\x89PNG"
    for args, needle in (
            (["--kind", "overlay"], "--kind overlay needs --photo IMAGE and --photo-extent-mm X0,X1,Y0,Y1"),
            (["--kind", "overlay", "--photo", tmp_path / "none.jpg", "--photo-extent-mm", "0,30,0,20"],
             "--photo: " + str(tmp_path / "none.jpg") + ": no such photo"),
            (["--kind", "overlay", "--photo", photo, "--photo-extent-mm", "30,0,0,20"],
             "--photo-extent-mm must be X0,X1,Y0,Y1 with X1 > X0 and Y1 > Y0, got 30,0,0,20"),
            (["--kind", "overlay", "--photo", photo, "--photo-extent-mm", "0,30,0"],
             "expected four numbers like 0,62,0,20, got '0,30,0'"),
            (["--kind", "heatmap", "--photo", photo], "--photo and --photo-extent-mm are for --kind overlay")):
        line = one_line_error(cli("show", scanned, *args, "-o", tmp_path / "bad.png"))
        assert needle in line, line
    assert not (tmp_path / "bad.png").exists()


def test_map_to_a_new_file_that_fails_leaves_no_copy(tmp_path, scanned, monkeypatch, capsys):
    from palpation import cli as palpation_cli
    from palpation import analysis

    def broken(*a, **k):
        raise ValueError("the spline through the samples is unstable")
    monkeypatch.setattr(analysis, "finish_map", broken)
    before = scanned.read_bytes()
    new = tmp_path / "new.h5"
    code = palpation_cli.main(["map", str(scanned), "-o", str(new)])
    assert code != 0 and not new.exists() and not list(tmp_path.glob(".*"))
    assert scanned.read_bytes() == before
    assert capsys.readouterr().err.count("\n") == 1


def test_show_overlay_refuses_a_photo_beside_the_map(tmp_path, scanned):
    import matplotlib.image as mpimg
    photo = tmp_path / "strip.png"
    mpimg.imsave(photo, np.full((30, 60, 3), 0.8))
    line = one_line_error(cli("show", scanned, "--kind", "overlay", "--photo", photo,
                              "--photo-extent-mm", "100,200,100,200", "-o", tmp_path / "o.png"))
    assert "the photo does not overlap the map" in line and not (tmp_path / "o.png").exists()
