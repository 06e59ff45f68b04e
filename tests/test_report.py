"""palpation report: one PDF page for a lab notebook, read back."""
import re

import maps
from tests.helpers import cli, one_line_error, small_config


def _pages(pdf: bytes) -> int:
    return len(re.findall(rb"/Type\s*/Page\b", pdf))


def test_report_is_one_pdf_page_naming_the_scan(tmp_path, scanned):
    out = tmp_path / "notebook.pdf"
    r = cli("report", scanned, "-o", out)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"Wrote {out}"
    pdf = out.read_bytes()
    assert pdf.startswith(b"%PDF") and _pages(pdf) == 1
    assert b"(Stiffness map report: s.h5)" in pdf and str(scanned.resolve()).encode() in pdf   # its metadata


def test_report_page_holds_the_config_the_detections_and_the_score(scanned):
    from palpation.report import DETECTION_COLUMNS, build_report
    page = build_report(scanned, dpi=60)
    from matplotlib.text import Text
    texts = [t.get_text() for t in page.findobj(Text)]
    head = next(t for t in texts if t.startswith("File: s.h5"))
    assert "status: complete" in head and "Points: 187 of 187 measured" in head
    assert "Plan: raster, X 4 to 20 mm, Y 4 to 14 mm, step 1 mm" in head and "Devices: stage sim" in head
    m = maps.load(scanned)
    (inc,) = m.inclusions
    (tab,) = [ax.tables[0] for ax in page.axes if ax.tables]
    cells = tab.get_celld()
    assert [cells[0, c].get_text().get_text() for c in range(len(DETECTION_COLUMNS))] == DETECTION_COLUMNS
    assert cells[1, 1].get_text().get_text() == f"{inc.center_mm[0]:.2f}"
    assert cells[1, 5].get_text().get_text() == f"{inc.peak_n_per_mm:.3f}"
    assert (2, 0) not in cells   # one inclusion, one row
    assert any(t.startswith("Against the simulation truth: recall 1.00, precision 1.00") for t in texts)
    pictures = [ax for ax in page.axes if ax.images]
    assert len(pictures) == 3 and all(ax.images[0].get_array().shape[0] > 100 for ax in pictures)


def test_report_of_an_unmapped_scan_and_bad_output(tmp_path, scanned):
    r = cli("scan", small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 40"), "-o", tmp_path / "cut.h5")
    assert r.returncode == 1
    out = tmp_path / "cut.pdf"
    r = cli("report", tmp_path / "cut.h5", "-o", out)
    assert r.returncode == 0, r.stderr
    assert _pages(out.read_bytes()) == 1
    assert "a report is a PDF; give -o a name ending in .pdf" in one_line_error(
        cli("report", scanned, "-o", tmp_path / "r.png"))
    assert "no such file" in one_line_error(cli("report", tmp_path / "none.h5"))
