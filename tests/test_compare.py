"""palpation compare and maps.compare: the difference map of two scans of one sample, its
uncertainty, and the detections matched one to one."""
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from tests.helpers import cli, one_line_error, small_config


@pytest.fixture(scope="module")
def second(tmp_path_factory):
    """The small job scanned again with another seed: the same ball, other noise."""
    d = tmp_path_factory.mktemp("seed8")
    out = d / "s8.h5"
    r = cli("scan", small_config(d, extra="[sim]\nseed = 8"), "-o", out, "--no-plot")
    assert r.returncode == 0, r.stderr
    return out


def _edited(src, dst, *, shift=(0.0, 0.0), drop_inclusions=True):
    """A copy of scan file ``src`` at ``dst`` with its map's grid moved by ``shift`` (mm)
    and (``drop_inclusions``) its stored detections removed."""
    import maps
    from maps import scanfile
    shutil.copyfile(src, dst)
    m = maps.load(src)
    moved = maps.StiffnessMap(m.x + shift[0], m.y + shift[1], m.stiffness,
                              {k: v for k, v in m.metadata.items() if isinstance(v, (int, float, str))})

    def edit(f):
        scanfile.write_map(f, moved)
        if drop_inclusions and "inclusions" in f["entry"]:
            del f["entry"]["inclusions"]
    scanfile.rewrite(dst, edit)
    return dst


def _json(*args):
    r = cli("compare", *args, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_a_file_against_itself_differs_nowhere_and_every_detection_matches_itself(scanned):
    d = _json(scanned, scanned)
    assert d["rms_difference"] == 0 and d["mean_difference"] == 0 and d["within_share"] == 1.0
    assert d["region_mm"] == [4.0, 20.0, 4.0, 14.0] and d["pixels"] == 161 * 101
    assert d["detections_a"] == "stored in the file" and len(d["inclusions_a"]) == 1
    assert [(m["a"], m["b"], m["dx_mm"], m["dy_mm"], m["distance_mm"], m["diameter_difference_mm"])
            for m in d["matches"]] == [(0, 0, 0.0, 0.0, 0.0, 0.0)]
    assert d["unmatched_a"] == [] and d["unmatched_b"] == []
    assert "sample noise" in d["uncertainty"] and d["sigma_a"] > 0   # a lattice map has no per-pixel std


def test_two_scans_of_one_phantom_differ_by_about_their_noise_and_find_the_same_ball(scanned, second):
    d = _json(scanned, second)
    noise = np.hypot(d["sigma_a"], d["sigma_b"])
    assert 0.3 * noise < d["rms_difference"] < 2 * noise
    assert abs(d["mean_difference"]) < 0.3 * noise
    assert d["within_share"] > 0.9
    assert len(d["matches"]) == 1 and d["matches"][0]["distance_mm"] < 0.3
    assert abs(d["matches"][0]["diameter_difference_mm"]) < 0.5
    r = cli("compare", scanned, second)   # and for a reader
    assert r.returncode == 0, r.stderr
    assert "common region: X 4..20 mm, Y 4..14 mm; 16261 pixels" in r.stdout
    assert "1 matched one to one" in r.stdout and "unmatched" not in r.stdout
    assert "its sample noise" in r.stdout and "no per-pixel std" in r.stdout


def test_a_shifted_map_gives_offsets_equal_to_the_shift(scanned, tmp_path):
    import maps
    from maps.compare import compare_maps
    a = _edited(scanned, tmp_path / "a.h5")                      # the same map, no stored detections
    b = _edited(scanned, tmp_path / "b.h5", shift=(1.5, -0.7))   # the map moved by (1.5, -0.7) mm
    ma, mb = maps.load(a), maps.load(b)
    # the detector on each map (the samples were not moved: the maps alone carry the shift)
    c = compare_maps(ma, mb, inclusions_a=list(maps.detect_inclusions(ma)), inclusions_b=list(maps.detect_inclusions(mb)))
    d = c.to_dict()
    assert d["region_mm"] == pytest.approx([5.5, 20.0, 4.0, 13.3])
    (m,) = d["matches"]
    assert (m["dx_mm"], m["dy_mm"]) == (pytest.approx(1.5, abs=0.02), pytest.approx(-0.7, abs=0.02))
    assert m["distance_mm"] == pytest.approx(np.hypot(1.5, 0.7), abs=0.02)
    assert m["diameter_difference_mm"] == pytest.approx(0, abs=0.05)
    assert d["rms_difference"] > 0.1   # the ball's edge moved: far beyond the noise there
    assert d["within_share"] < 0.9


def test_a_file_that_stores_no_detections_is_detected_as_the_engine_detects(scanned, tmp_path):
    import maps
    a = _edited(scanned, tmp_path / "a.h5")
    d = _json(scanned, a)
    assert d["detections_a"] == "stored in the file" and d["detections_b"].startswith("detected now")
    (m,) = d["matches"]   # on its samples, as the scan found it: the same ball, to the micrometre
    (stored,) = maps.load(scanned).inclusions
    assert m["distance_mm"] < 1e-6 and d["inclusions_b"][0]["diameter_mm"] == pytest.approx(stored.diameter_mm)


def test_maps_without_a_common_region_are_one_line_naming_both_files(scanned, tmp_path):
    far = _edited(scanned, tmp_path / "far.h5", shift=(40.0, 0.0))
    line = one_line_error(cli("compare", scanned, far))
    assert f"{scanned} and {far} have no common region" in line
    assert "X 4..20" in line and "X 44..60" in line


def test_a_line_scan_is_refused_in_one_line(scanned, tmp_path):
    line_scan = tmp_path / "line.h5"
    r = cli("scan", small_config(tmp_path, extra="[scan]\ny_mm = [9.0, 9.5]"), "-o", line_scan, "--no-plot")
    assert r.returncode == 0, r.stderr
    msg = one_line_error(cli("compare", scanned, line_scan))
    assert f"{line_scan}: is a line scan (a map of one row)" in msg


def test_the_difference_picture_is_a_png_of_the_figure_size(scanned, second, tmp_path):
    from matplotlib.image import imread
    out = tmp_path / "diff.png"
    r = cli("compare", scanned, second, "-o", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().endswith(f"Difference picture: {out}")
    img = imread(out)
    # 10 in wide at 120 dpi; a 16 x 10 mm region drawn to scale: 0.8 * 10 * 10/16 + 1.6 in high
    assert img.shape[1] == 1200 and img.shape[2] in (3, 4)
    assert img.shape[0] == pytest.approx(120 * (0.8 * 10 * 10.1 / 16.1 + 1.6), abs=3)
    piped = cli("compare", scanned, second, "-o", "-")   # the picture on stdout, the text on stderr
    assert piped.returncode == 0 and "PNG" in piped.stdout[:8] and "common region" not in piped.stdout
    assert "common region: X 4..20" in piped.stderr and "Difference picture: -" in piped.stderr
    line = one_line_error(cli("compare", scanned, second, "-o", "-", "--json"))
    assert "would both write standard output" in line
    before = scanned.read_bytes()
    assert "a picture needs one of the extensions" in one_line_error(cli("compare", scanned, second, "-o", scanned))
    assert scanned.read_bytes() == before


# -- the library ------------------------------------------------------------------------------

def _plane(x, y, offset=0.0, std=None, noise=None):
    import maps
    X, Y = np.meshgrid(x, y)
    meta = {}
    if std is not None:
        meta["std"] = np.full(X.shape, std)
    if noise is not None:
        meta["noise_sigma_n_per_mm"] = noise
    return maps.StiffnessMap(np.asarray(x, float), np.asarray(y, float), 0.2 + 0.01 * X - 0.004 * Y + offset, meta)


def test_b_is_resampled_onto_a_grid_in_the_overlap_and_the_uncertainty_is_what_the_maps_carry():
    from maps.compare import compare_maps
    a = _plane(np.arange(0, 20.01, 0.1), np.arange(0, 10.01, 0.1), std=0.03)
    # another grid (0.25 mm, offset by 0.05 mm): a plane is interpolated exactly
    b = _plane(np.arange(5.05, 30, 0.25), np.arange(-4.95, 8, 0.25), offset=0.05, std=0.03)
    c = compare_maps(a, b)
    assert c.region_mm == pytest.approx((5.05, 20.0, 0.0, 7.8))
    assert c.x[0] == pytest.approx(5.1) and c.x[-1] == pytest.approx(20.0) and c.y[-1] == pytest.approx(7.8)
    assert c.difference.shape == (len(c.y), len(c.x)) and c.pixels == c.difference.size
    assert c.mean_difference == pytest.approx(0.05) and c.rms_difference == pytest.approx(0.05)
    assert "per-pixel posterior std" in c.uncertainty and c.sigma_a is None
    assert c.within_share == 1.0   # 0.05 < 2 sqrt(2) 0.03
    tight = compare_maps(_plane(a.x, a.y, std=0.01), _plane(b.x, b.y, offset=0.05, std=0.01))
    assert tight.within_share == 0.0   # 0.05 > 2 sqrt(2) 0.01
    mixed = compare_maps(_plane(a.x, a.y, std=0.01), _plane(b.x, b.y, offset=0.05, noise=0.03))
    assert mixed.sigma_b == 0.03 and "sample noise 0.03" in mixed.uncertainty and mixed.within_share == 1.0
    unknown = compare_maps(_plane(a.x, a.y), b)
    assert unknown.within_share is None and unknown.sigma is None and "no std and no noise figure" in unknown.uncertainty


def test_maps_of_different_quantities_or_a_line_are_refused():
    from maps.compare import compare_maps
    a = _plane(np.arange(0, 10.01, 0.5), np.arange(0, 10.01, 0.5))
    b = _plane(a.x, a.y)
    b.metadata["quantity"] = "modulus"
    with pytest.raises(ValueError, match="A is a stiffness map .N/mm. and B a modulus map .kPa."):
        compare_maps(a, b)
    with pytest.raises(ValueError, match="B: is a line scan"):
        compare_maps(a, _plane(a.x, [5.0]))
    holes = _plane(a.x, a.y)
    holes.stiffness[:] = np.nan
    with pytest.raises(ValueError, match="no point there is measured in both"):
        compare_maps(a, holes)


def _inc(x, y, d=3.0):
    from maps import Inclusion
    return Inclusion((float(x), float(y)), d, 1.0, 2.0, np.pi * d * d / 4, snr=10.0)


def test_detections_are_paired_one_to_one_by_least_total_distance_within_the_gate():
    from maps.compare import match_detections, match_gate_mm
    # nearest first would pair A#2 with B#1 (1 mm) and leave A#1 and B#2 5 mm apart, beyond
    # the 3 mm gate; the assignment pairs both within it (2 mm each)
    a = [_inc(0, 0), _inc(3, 0), _inc(40, 40)]
    b = [_inc(2, 0), _inc(5, 0), _inc(-30, 0)]
    matches, ua, ub = match_detections(a, b)
    assert [(m.a, m.b) for m in matches] == [(0, 0), (1, 1)]
    assert [m.distance_mm for m in matches] == [2.0, 2.0] and ua == [2] and ub == [2]
    assert match_gate_mm(3.0, 4.0) == 3.0 and match_gate_mm(13.0, 8.0) == 6.5
    # a 12 mm ball's counterpart 5 mm off is the same ball (within its radius), not with a 3 mm gate
    assert len(match_detections([_inc(0, 0, 12)], [_inc(5, 0, 12)])[0]) == 1
    assert len(match_detections([_inc(0, 0, 12)], [_inc(5, 0, 12)], gate_mm=3.0)[0]) == 0
    m = match_detections([_inc(1, 2, 8.0)], [replace(_inc(1.5, 1.0), diameter_mm=8.5)])[0][0]
    assert (m.dx_mm, m.dy_mm, m.diameter_difference_mm) == (0.5, -1.0, 0.5)
    assert match_detections([], b) == ([], [], [0, 1, 2])
