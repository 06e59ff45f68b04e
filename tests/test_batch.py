"""info, detect and export over several scan files: one bad file is its one line and its
summary row, the others' results are kept, and the exit code says a file failed."""
import csv
import json

import pytest

from tests.helpers import cli, one_line_error


@pytest.fixture(scope="module")
def files(scanned, tmp_path_factory):
    """Two good scan files (copies of one scan), one that is not HDF5, one missing."""
    d = tmp_path_factory.mktemp("batch")
    good1, good2 = d / "one.h5", d / "two.h5"
    good1.write_bytes(scanned.read_bytes())
    good2.write_bytes(scanned.read_bytes())
    bad = d / "bad.h5"
    bad.write_bytes(b"not a scan file\n" * 4)
    return d, good1, bad, good2, d / "missing.h5"


def _rows(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_info_of_several_files_reports_the_bad_one_and_goes_on(files):
    d, good1, bad, good2, missing = files
    summary = d / "info.csv"
    r = cli("info", good1, bad, good2, missing, "--summary", summary)
    assert r.returncode == 2
    errors = r.stderr.strip().splitlines()
    assert len(errors) == 2 and all(e.startswith("palpation: error: ") for e in errors)
    assert str(bad) in errors[0] and "not an HDF5 file" in errors[0] and f"{missing}: no such file" in errors[1]
    assert r.stdout.count("  status:     complete") == 2   # both good files' whole report
    assert r.stdout.strip().endswith(f"4 files: 2 done, 2 failed; summary: {summary}")
    rows = _rows(summary)
    assert [(x["file"], x["result"]) for x in rows] == [(str(good1), "ok"), (str(bad), "error"), (str(good2), "ok"),
                                                         (str(missing), "error")]
    ok = rows[0]
    assert (ok["status"], ok["points_done"], ok["points_usable"], ok["detections"]) == ("complete", "187", "187", "1")
    assert float(ok["background_n_per_mm"]) == pytest.approx(0.2, abs=0.03) and 0 < float(ok["noise_n_per_mm"]) < 0.05
    assert (ok["recall"], ok["precision"], ok["error"]) == ("1", "1", "")
    assert rows[1]["error"] == errors[0][len("palpation: error: "):] and rows[1]["points_done"] == ""


def test_one_file_without_a_summary_is_the_command_as_it_was(files):
    d, good1, bad, *_ = files
    r = cli("info", good1)
    assert r.returncode == 0 and r.stdout.startswith(f"{good1}\n") and "files:" not in r.stdout
    assert "not an HDF5 file" in one_line_error(cli("info", bad))
    one = d / "one.csv"
    assert cli("info", good1, "--summary", one).returncode == 0   # a summary of one file: its one row
    assert [x["result"] for x in _rows(one)] == ["ok"]


def test_detect_over_several_files_stores_each_and_summarises_its_result(files):
    d, good1, bad, good2, _ = files
    summary = d / "detect.csv"
    r = cli("detect", good1, bad, good2, "--summary", summary, "--threshold-sigma", "6", "--store")
    assert r.returncode == 2
    assert r.stdout.count("Parameters: threshold_sigma 6") == 2
    rows = _rows(summary)
    assert [x["result"] for x in rows] == ["ok", "error", "ok"]
    assert [x["detections"] for x in rows] == ["1", "", "1"] and rows[0]["stored"] == "true"
    assert "not an HDF5 file" in rows[1]["error"]
    # what detect measured is what info then reads back from the file
    again = d / "again.csv"
    assert cli("info", good1, good2, "--summary", again).returncode == 0
    for a, b in zip(_rows(again), rows[::2]):
        assert (a["background_n_per_mm"], a["noise_n_per_mm"]) == (b["background_n_per_mm"], b["noise_n_per_mm"])
    js = cli("detect", good1, bad, "--json")
    lines = [json.loads(x) for x in js.stdout.splitlines()]
    assert js.returncode == 2 and [x["file"] for x in lines] == [str(good1), str(bad)]
    assert len(lines[0]["inclusions"]) == 1 and "not an HDF5 file" in lines[1]["error"]


def test_export_of_several_files_writes_one_csv_each_named_by_stem(files):
    d, good1, bad, good2, _ = files
    summary = d / "export.csv"
    r = cli("export", good1, bad, good2, "--csv", d / "{stem}_points.csv", "--summary", summary)
    assert r.returncode == 2
    rows = _rows(summary)
    assert [(x["result"], x["rows"], x["csv"]) for x in rows] == [
        ("ok", "187", str(d / "one_points.csv")), ("error", "", ""), ("ok", "187", str(d / "two_points.csv"))]
    assert len(_rows(d / "two_points.csv")) == 187
    line = one_line_error(cli("export", good1, good2, "--csv", d / "all.csv"))
    assert "with 2 scan files, give a name with {stem} in it" in line
    other = d / "sub"
    other.mkdir()
    (other / "one.h5").write_bytes(good1.read_bytes())
    line = one_line_error(cli("export", good1, other / "one.h5", "--csv", d / "{stem}.csv"))
    assert "have one stem, 'one'" in line


def test_a_summary_is_never_written_over_an_input_or_another_file(files):
    d, good1, _, good2, _ = files
    notes = d / "notes.txt"
    notes.write_text("my notes\n")
    assert "is not a palpation summary" in one_line_error(cli("info", good1, good2, "--summary", notes))
    assert notes.read_text() == "my notes\n"
    before = good1.read_bytes()
    assert "which this command reads" in one_line_error(cli("info", good1, good2, "--summary", good1))
    assert good1.read_bytes() == before
    assert "would interleave" in one_line_error(cli("info", good1, good2, "--summary", "-"))
    out = d / "{stem}.csv"
    line = one_line_error(cli("export", good1, good2, "--csv", out, "--summary", d / "one.csv"))
    assert "is also the CSV written for a scan file" in line


def test_ctrl_c_in_a_batch_keeps_the_rows_so_far_in_the_summary(files, monkeypatch):
    from palpation.commands import viewing
    d, good1, _, good2, _ = files
    real = viewing._info_one

    def second_interrupted(args):
        if args.scan == str(good2):
            raise KeyboardInterrupt
        return real(args)
    monkeypatch.setattr(viewing, "_info_one", second_interrupted)
    summary = d / "stopped.csv"
    r = cli("info", good1, good2, good1, "--summary", summary)
    assert "interrupted by Ctrl+C" in one_line_error(r, code=1)
    assert [(x["result"], x["error"]) for x in _rows(summary)] == [("ok", ""), ("not run", "interrupted"),
                                                                   ("not run", "interrupted")]
