"""palpation report: a PDF for a lab notebook, read back (pypdf)."""
import re

import numpy as np

import maps
from tests.helpers import cli, one_line_error, small_config


def _pages(pdf: bytes) -> int:
    return len(re.findall(rb"/Type\s*/Page\b", pdf))


def _read_back(pdf_path):
    """Each page of the PDF as (text fragments with their effective size in pt, the
    (width, height) of each image it draws), read with pypdf."""
    from pypdf import PdfReader
    out = []
    for page in PdfReader(pdf_path).pages:
        frags = []

        def visit(text, cm, tm, font, size):
            if text.strip():   # the size as set on the page: Tf times the text and user matrices' scale
                scale = abs(tm[0] * tm[3] - tm[1] * tm[2]) ** 0.5 * abs(cm[0] * cm[3] - cm[1] * cm[2]) ** 0.5
                frags.append((text.strip(), size * scale))
        page.extract_text(visitor_text=visit)
        images = [(im.image.width, im.image.height) for im in page.images]
        out.append((frags, images))
    return out


def test_report_is_a_vector_pdf_naming_the_scan_no_type_under_7_pt(tmp_path, scanned):
    from palpation.report import MIN_FONT_PT
    out = tmp_path / "notebook.pdf"
    r = cli("report", scanned, "-o", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"Wrote {out}"
    pdf = out.read_bytes()
    assert pdf.startswith(b"%PDF") and _pages(pdf) == 3   # the run and map; plan and path; the surfaces
    assert b"(Stiffness map report: s.h5)" in pdf and str(scanned.resolve()).encode() in pdf   # its metadata
    pages = _read_back(out)
    sizes = [size for frags, _ in pages for _, size in frags]
    # (1e-6 pt: a rotated label's matrix in the PDF's printed decimals)
    assert len(sizes) > 100 and min(sizes) >= MIN_FONT_PT - 1e-6, sorted(sizes)[:5]
    # vector: the text is text, and the only pictures are the maps' own pixels and colour bars
    m, h = maps.load(scanned), maps.load_surface(scanned)
    grids = {m.stiffness.shape[::-1], h.stiffness.shape[::-1]}
    drawn = {im for _, images in pages for im in images}
    assert m.stiffness.shape[::-1] in drawn
    assert all(im in grids or min(im) <= 32 for im in drawn), (drawn, grids)   # a colour bar: a strip
    first = " ".join(t for t, _ in pages[0][0])
    assert "Against the simulation truth: recall 1.00, precision 1.00" in first
    assert "Plan as planned" in " ".join(t for t, _ in pages[1][0])
    assert "Path as taken, in the order measured: 187 of 187 points measured" in " ".join(t for t, _ in pages[1][0])


def test_the_reports_table_is_the_stored_detections_read_back_from_the_pdf(tmp_path, scanned):
    from palpation.report import DETECTION_COLUMNS
    out = tmp_path / "r.pdf"
    assert cli("report", scanned, "-o", out).returncode == 0
    (inc,) = maps.load(scanned).inclusions
    cells = {t for t, _ in _read_back(out)[0][0]}
    assert set(DETECTION_COLUMNS) <= cells
    assert f"{inc.center_mm[0]:.2f} ± {inc.x_std_mm:.2f}" in cells and f"{inc.center_mm[1]:.2f} ± {inc.y_std_mm:.2f}" in cells
    assert f"{inc.diameter_mm:.2f} ± {inc.diameter_std_mm:.2f}" in cells
    assert f"{inc.depth_mm:.2f} ± {inc.depth_std_mm:.2f}" in cells
    assert f"{inc.peak_n_per_mm:.3f}" in cells and f"{inc.snr:.1f}" in cells
    assert 0 < inc.x_std_mm < 0.5 and 0 < inc.y_std_mm < 0.5   # the fit's own errors, stored with the centre


def test_report_page_holds_the_config_the_detections_and_the_score(scanned):
    from matplotlib.text import Text

    from palpation.report import DETECTION_COLUMNS, build_report
    page, plan, surfaces = build_report(scanned)
    texts = [t.get_text() for t in page.findobj(Text)]
    head = next(t for t in texts if t.startswith("File: s.h5"))
    assert "status: complete" in head and "Points: 187 of 187 measured" in head
    assert "Plan: raster, X 4 to 20 mm, Y 4 to 14 mm, step 1 mm" in head and "Devices: stage sim" in head
    m = maps.load(scanned)
    (inc,) = m.inclusions
    (tab,) = [ax.tables[0] for ax in page.axes if ax.tables]
    cells = tab.get_celld()
    assert [cells[0, c].get_text().get_text() for c in range(len(DETECTION_COLUMNS))] == DETECTION_COLUMNS
    assert cells[1, 1].get_text().get_text() == f"{inc.center_mm[0]:.2f} ± {inc.x_std_mm:.2f}"
    assert cells[1, 5].get_text().get_text() == f"{inc.peak_n_per_mm:.3f}"
    assert (2, 0) not in cells   # one inclusion, one row
    assert any(t.startswith("Against the simulation truth: recall 1.00, precision 1.00") for t in texts)
    (heat,) = [ax for ax in page.axes if ax.images]
    assert heat.images[0].get_array().shape == m.stiffness.shape   # the map itself, not a picture of it
    # the plan as planned: every row pending, in row order; the path as taken: by time
    planned, taken = [ax for ax in plan.axes if ax.get_title().startswith(("Plan", "Path"))]
    s = maps.read_samples(scanned)
    x, y = planned.lines[0].get_data()
    np.testing.assert_array_equal(x, s.x) and np.testing.assert_array_equal(y, s.y)
    x, y = taken.lines[0].get_data()
    order = np.argsort(s.time, kind="stable")
    np.testing.assert_array_equal(x, s.x[order])
    assert any(ax.name == "3d" for ax in surfaces.axes)   # Fig. 15


def test_a_long_table_goes_on_over_more_pages(scanned, monkeypatch):
    from palpation import report
    m = maps.load(scanned)
    many = [m.inclusions[0]] * (report.FIRST_PAGE_ROWS + report.MORE_PAGE_ROWS + 3)
    monkeypatch.setattr(report, "_analysis", lambda *a: (many, ""))
    pages = report.build_report(scanned)
    tables = [ax.tables[0] for p in pages for ax in p.axes if ax.tables]
    rows = [max(r for r, _ in t.get_celld()) for t in tables]   # the header is row 0
    assert rows == [report.FIRST_PAGE_ROWS, report.MORE_PAGE_ROWS, 3] and len(pages) == 3 + 2
    assert tables[2].get_celld()[3, 0].get_text().get_text() == str(len(many))   # numbered on


def test_report_of_an_unmapped_scan_and_bad_output(tmp_path, scanned):
    r = cli("scan", small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 40"), "-o", tmp_path / "cut.h5")
    assert r.returncode == 1
    out = tmp_path / "cut.pdf"
    r = cli("report", tmp_path / "cut.h5", "-o", out)
    assert r.returncode == 0, r.stderr
    assert _pages(out.read_bytes()) == 3   # no stored map: drawn from the points measured so far
    assert "a report is a PDF; give -o a name ending in .pdf" in one_line_error(
        cli("report", scanned, "-o", tmp_path / "r.png"))
    assert "no such file" in one_line_error(cli("report", tmp_path / "none.h5"))
