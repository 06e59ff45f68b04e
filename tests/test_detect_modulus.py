"""Detection on the Hertz modulus map (``[detect] signal = "modulus"``): a spherical tip
on the simulated rig's Hertzian phantom, its modulus map, its own bump table, and the
commands that show, store and report which signal the balls were found in."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

import maps
from maps.bump import BumpModel
from tests.helpers import cli, one_line_error, small_config

#: a Hertzian strip (the simulated phantom's 0.1 MPa silicone, a 0.75 mm spherical tip)
#: with one 8 mm ball at 1 mm depth, scanned on 21 x 15 points with detection on the modulus
HERTZ = """
[scan]
x_mm = [2.0, 22.0]
y_mm = [2.0, 16.0]

[sim.phantom]
contact = "hertz"

[[sim.phantom.inclusions]]
center_mm = [12.0, 9.0]
diameter_mm = 8.0
depth_mm = 1.0

[detect]
signal = "modulus"
"""


@pytest.fixture(scope="module")
def hertz_scan(tmp_path_factory):
    d = tmp_path_factory.mktemp("hertz")
    # the small job's own ball replaced: [[sim.phantom.inclusions]] given here is the only one
    cfg = small_config(d, extra=HERTZ)
    text = cfg.read_text()
    assert text.count("[[sim.phantom.inclusions]]") == 1, text
    out = d / "h.h5"
    r = cli("scan", cfg, "-o", out, "--no-plot", timeout=300)
    assert r.returncode == 0, r.stderr
    return out


def _ideal_excess(h_mm, indent_mm, *, R=0.75, T=15.0):
    """The fitted modulus's relative excess over a layer h against the sample's own T,
    for a noise-free ramp to ``indent_mm`` through the sphere's thin-layer law
    (Dimitriadis et al. 2002) and the Hertz fit with T's correction: the physics the
    modulus table is fitted to, without the rig."""
    from maps.contact import fit_hertz, hertz_force, thin_layer_factor

    d = np.linspace(-0.1, indent_mm, 60)
    dd = np.clip(d, 0.0, None)
    f = hertz_force(dd, 100.0, 0.0, tip_radius_mm=R) * thin_layer_factor(np.sqrt(R * dd) / h_mm)
    e = fit_hertz(d, f, tip_radius_mm=R, thickness_mm=T).modulus_kpa
    f0 = hertz_force(dd, 100.0, 0.0, tip_radius_mm=R) * thin_layer_factor(np.sqrt(R * dd) / T)
    return e / fit_hertz(d, f0, tip_radius_mm=R, thickness_mm=T).modulus_kpa - 1.0


def test_the_modulus_table_is_the_spheres_thin_layer_law_at_its_contact_size():
    """The stored modulus table (fitted to the rig's scans) against an ideal ramp to the
    indentation its contact size records, D = s^2 / R: over the top of balls 1-3 mm deep
    within 15 %, as the stiffness table is held to its refit (the rig's ramps read a
    little lower: its tip travels less than its stage). Carried to a 1.3 times larger
    contact (a deeper ramp, a softer tissue), it grows as that law grows, within 5 %."""
    mod = BumpModel.stored("modulus").with_layer(15.0)
    assert "--signal modulus" in mod.note and np.isfinite(mod.contact_mm)
    R, s0 = 0.75, mod.contact_mm
    top = lambda m, z: m.excess(np.array([0.0]), np.array([0.0]), [[0.0, 0.0, 8.0, z]])[0]  # noqa: E731
    for z in (1.0, 2.0, 3.0):
        assert top(mod, z) == pytest.approx(_ideal_excess(z, s0 * s0 / R), rel=0.15), z
        grown = top(mod.at_contact(1.3 * s0), z) / top(mod, z)
        law = _ideal_excess(z, (1.3 * s0) ** 2 / R) / _ideal_excess(z, s0 * s0 / R)
        assert grown == pytest.approx(law, rel=0.05), z
        assert grown > 1.3   # and it does grow: the stored table alone would miss it
    # the stiffness table has no contact size to carry: a flat punch's footprint is fixed
    with pytest.raises(ValueError, match="no contact size"):
        BumpModel.stored("stiffness").at_contact(0.7)
    with pytest.raises(ValueError, match="contact_mm must be a positive"):
        mod.at_contact(-1.0)
    with pytest.raises(ValueError, match="signal must be one of"):
        BumpModel.stored("height")


def test_the_ball_is_found_on_the_modulus_map_with_its_size_and_depth(hertz_scan):
    r = cli("detect", hertz_scan, "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["signal"] == "modulus"
    assert out["background_n_per_mm"] is None
    # the phantom's silicone is 0.1 MPa: the background modulus is its 100 kPa
    assert out["background_kpa"] == pytest.approx(100.0, rel=0.08)
    incs = out["inclusions"]
    assert len(incs) == 1, incs
    inc = incs[0]
    assert np.hypot(inc["center_mm"][0] - 12.0, inc["center_mm"][1] - 9.0) < 0.6
    # within three of the fit's stated errors (the table's systematic term included)
    assert abs(inc["diameter_mm"] - 8.0) < 3 * inc["diameter_std_mm"], inc
    assert abs(inc["depth_mm"] - 1.0) < 3 * inc["depth_std_mm"], inc
    assert inc["peak_kpa"] > 1.3 * out["background_kpa"]
    # the peak in N/mm is read on the stiffness map, under the ball
    m = maps.load(hertz_scan)
    assert inc["peak_n_per_mm"] <= np.nanmax(m.stiffness) + 1e-12
    assert inc["peak_n_per_mm"] > np.nanmedian(m.stiffness)


def test_info_show_and_report_name_the_signal(hertz_scan, tmp_path):
    r = cli("info", hertz_scan)
    assert r.returncode == 0, r.stderr
    assert "(found on the modulus map)" in r.stdout and "also modulus" in r.stdout
    m = maps.load(hertz_scan)
    assert m.metadata["detection_signal"] == "modulus"
    assert np.isfinite(m.inclusions[0].peak_kpa)
    # show: the map drawn is the one the balls were found in, labelled in kPa
    png = tmp_path / "m.png"
    r = cli("show", hertz_scan, "--kind", "heatmap", "-o", png)
    assert r.returncode == 0 and png.stat().st_size > 0, r.stderr
    from maps import plots
    view = maps.layer_map(m, "modulus")
    fig = plots.plot_heatmap(view, inclusions=m.inclusions)
    axes = fig.axes + [c for ax in fig.axes for c in ax.child_axes]   # the colour bar is an inset
    labels = [ax.get_xlabel() + ax.get_ylabel() for ax in axes]
    assert any("Hertz modulus (kPa)" in t for t in labels), labels
    assert any("kPa" in t.get_text() for t in fig.axes[0].texts)   # the ball's label gives its peak modulus
    np.testing.assert_array_equal(view.stiffness, m.metadata["modulus"])
    assert "quantity" not in m.metadata   # layer_map leaves its input alone
    # the report: the modulus map with the table's peak modulus column
    from palpation.report import build_report
    from matplotlib.text import Text
    page = build_report(hertz_scan)[0]
    texts = [t.get_text() for t in page.findobj(Text)]
    assert any("detection on the modulus" in t for t in texts), texts
    captions = [ax.get_title() for ax in page.axes]
    assert any(t.startswith("Map: Hertz modulus, detections") for t in captions), captions
    cells = [c.get_text().get_text() for ax in page.axes for tab in ax.tables for c in tab.get_celld().values()]
    assert "peak (kPa)" in cells


def test_detect_again_on_the_stiffness_stores_that_signal(hertz_scan, tmp_path):
    f = tmp_path / "again.h5"
    f.write_bytes(hertz_scan.read_bytes())
    r = cli("detect", f, "--signal", "stiffness", "--json", "--store")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["signal"] == "stiffness" and "background_kpa" not in out
    assert all(i["peak_kpa"] is None for i in out["inclusions"])
    assert maps.load(f).metadata["detection_signal"] == "stiffness"
    assert "found on the modulus" not in cli("info", f).stdout


def test_a_file_from_before_the_choice_reads_as_stiffness_detections(hertz_scan, tmp_path):
    f = tmp_path / "old.h5"
    f.write_bytes(hertz_scan.read_bytes())
    with h5py.File(f, "r+") as h:
        g = h["entry/inclusions"]
        del g["peak_kpa"]
        del g.attrs["signal"]
    m = maps.load(f)
    assert m.metadata["detection_signal"] == "stiffness"
    assert len(m.inclusions) == 1 and np.isnan(m.inclusions[0].peak_kpa)


@pytest.mark.parametrize("extra, words", [
    ('[probe]\nsurface = "fixed"\n[detect]\nsignal = "modulus"', ['signal = "modulus"', "raster", "search"]),
    ('[scan]\nstrategy = "sliding"\n[detect]\nsignal = "modulus"', ['signal = "modulus"', "raster"]),
    ('[detect]\nsignal = "elastic"', ["[detect] signal", "elastic"]),
])
def test_a_modulus_detection_the_scan_cannot_give_is_a_one_line_error(tmp_path, extra, words):
    r = cli("scan", small_config(tmp_path, extra=extra), "-o", tmp_path / "o.h5", "--no-plot")
    line = one_line_error(r)
    assert all(w in line for w in words), line
    assert not (tmp_path / "o.h5").exists()


def test_a_map_without_a_modulus_layer_says_so(scanned_linear_map=None):
    x, y = np.meshgrid(np.arange(0.0, 20.0), np.arange(0.0, 15.0))
    k = 0.2 + 0.001 * x
    m = maps.build_map(x.ravel(), y.ravel(), k.ravel())
    with pytest.raises(ValueError, match="no modulus map .*signal = \"stiffness\", or --signal stiffness"):
        maps.detect_inclusions(m, signal="modulus")
    with pytest.raises(ValueError, match="signal must be one of"):
        maps.detect_inclusions(m, signal="height")
    with pytest.raises(ValueError, match="no modulus map"):
        maps.layer_map(m, "modulus")


def test_show_refuses_a_signal_for_a_picture_without_a_map(hertz_scan, tmp_path):
    r = cli("show", hertz_scan, "--kind", "path", "--signal", "modulus", "-o", tmp_path / "p.png")
    line = one_line_error(r)
    assert "--signal modulus" in line and "--kind path" in line
    assert not (tmp_path / "p.png").exists()


def test_a_softer_tissue_indents_deeper_and_the_table_follows(tmp_path):
    """A 30 kPa strip: the 0.02 N threshold contact comes later than on the 100 kPa the
    table was fitted on, so the ramps indent deeper, the contact size the map records is
    larger, and the ball's bump higher at the same depth. The table carried to that size
    reads the ball's depth; the table as stored reads it shallow."""
    cfg = small_config(tmp_path, extra=HERTZ + "\n[sim.phantom]\nyoungs_modulus_mpa = 0.03\n")
    out = tmp_path / "soft.h5"
    r = cli("scan", cfg, "-o", out, "--no-plot", timeout=300)
    assert r.returncode == 0, r.stderr
    m, s = maps.load(out), maps.read_samples(out)
    assert np.mean(s.surface_z == s.contact_z) < 0.5   # most ramps' stiffness starts at the threshold
    stored = BumpModel.stored("modulus")
    # the ramps' indentation: the threshold's lag, where Hertz's push reaches 0.02 N
    # (4/3 E/(1 - nu^2) sqrt(R) d^1.5), and the 0.5 mm past it
    from palpation.procedure import indentation_mm
    lag = (0.02 / (4 / 3 * 30e3 / 0.75 * np.sqrt(0.75e-3))) ** (2 / 3) * 1e3
    assert np.nanmedian(indentation_mm(s, 0.5)) == pytest.approx(lag + 0.5, rel=0.1)
    assert m.metadata["modulus_contact_mm"] > 1.1 * stored.contact_mm
    u = s.usable & np.isfinite(s.modulus)
    carried = maps.detect_inclusions(m, samples=(s.x[u], s.y[u], s.modulus[u]), signal="modulus")
    as_stored = maps.detect_inclusions(m, samples=(s.x[u], s.y[u], s.modulus[u]), signal="modulus", model=stored)
    assert len(carried) == 1 and len(as_stored) == 1
    assert abs(carried[0].depth_mm - 1.0) < 3 * carried[0].depth_std_mm, carried[0]
    assert as_stored[0].depth_mm < carried[0].depth_mm
    assert as_stored[0].depth_mm < 1.0   # shallow (by how much next to the carried one's error is chance)


def test_the_report_and_a_fresh_detection_name_the_signal_last_used(hertz_scan, tmp_path):
    """Detected again on the stiffness: the report's header says so (not the config's
    modulus), and a note the scan left about an earlier detection attempt is gone."""
    from palpation.report import build_report
    f = tmp_path / "again.h5"
    f.write_bytes(hertz_scan.read_bytes())
    with h5py.File(f, "r+") as h:   # as a scan whose modulus detection gave nothing leaves it
        h["entry/map"].attrs["detection"] = "none: no modulus map"
    r = cli("detect", f, "--signal", "stiffness", "--store")
    assert r.returncode == 0 and "No detection" not in r.stdout, r.stdout
    with h5py.File(f, "r") as h:
        assert "detection" not in h["entry/map"].attrs
    from matplotlib.text import Text
    texts = [t.get_text() for t in build_report(f)[0].findobj(Text)]
    assert any("detection on the stiffness" in t for t in texts), texts


def test_scattered_points_refuse_the_modulus_with_the_fix(hertz_scan, tmp_path):
    """Imports are scattered points, detected on their stiffness: a config asking for the
    modulus is refused before anything is written, and so is --signal modulus on a file
    of scattered points, each naming the fix."""
    csv = tmp_path / "records.csv"
    assert cli("export", hertz_scan, "-o", csv).returncode == 0
    cfg = tmp_path / "c.toml"
    cfg.write_text('[detect]\nsignal = "modulus"\n')
    line = one_line_error(cli("import", "probing", csv, "-o", tmp_path / "imp.h5", "--config", cfg))
    assert 'signal = "modulus"' in line and 'set signal = "stiffness"' in line
    assert not (tmp_path / "imp.h5").exists()
    assert cli("import", "probing", csv, "-o", tmp_path / "imp.h5", "--no-plot").returncode == 0
    line = one_line_error(cli("detect", tmp_path / "imp.h5", "--signal", "modulus"))
    assert "scattered" in line and "--signal stiffness" in line
