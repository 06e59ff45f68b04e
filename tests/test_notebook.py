"""The lab notebook: what a scan file keeps of every detection run, and the pictures
drawn from it follow what it holds."""
import dataclasses
import hashlib
import json

import h5py
import pytest

import maps
from maps import scanfile
from tests.helpers import cli, one_line_error


def _rows(incs) -> list:
    """Inclusions as comparable rows (NaN fields equal to NaN)."""
    return [repr(dataclasses.astuple(i)) for i in incs]


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture
def copy(scanned, tmp_path):
    f = tmp_path / "s.h5"
    f.write_bytes(scanned.read_bytes())
    return f


def test_a_trial_detection_changes_nothing_in_the_file(copy):
    before = _digest(copy)
    stored = maps.load(copy).inclusions
    r = cli("detect", copy, "--threshold-sigma", "1000")
    assert r.returncode == 0, r.stderr
    assert "No inclusions detected." in r.stdout
    assert "not stored: a trial; --store keeps these as the file's detections" in r.stdout
    assert json.loads(cli("detect", copy, "--json", "--threshold-sigma", "1000").stdout)["stored"] is False
    assert _digest(copy) == before and _rows(maps.load(copy).inclusions) == _rows(stored)


def test_every_stored_run_is_kept_with_its_parameters_the_latest_current(copy):
    first = maps.load(copy).inclusions
    assert len(first) == 1
    r = cli("detect", copy, "--threshold-sigma", "1000", "--store")
    assert r.returncode == 0, r.stderr
    assert "stored in the file, the earlier detections kept" in r.stdout
    assert maps.load(copy).inclusions == []   # the latest is what the file's readers get
    runs = scanfile.detection_runs(copy)
    assert [r["current"] for r in runs] == [False, True]
    assert _rows(runs[0]["inclusions"]) == _rows(first) and runs[0]["stored_by"] == "palpation scan"
    assert runs[0]["parameters"]["threshold_sigma"] == 5.0
    assert runs[1]["parameters"]["threshold_sigma"] == 1000
    assert runs[1]["stored_by"] == "palpation detect --threshold-sigma 1000 --store"
    assert runs[0]["stored_at"] <= runs[1]["stored_at"]
    # a third run: the two before it stay, in order
    assert cli("detect", copy, "--store").returncode == 0
    runs = scanfile.detection_runs(copy)
    assert [len(r["inclusions"]) for r in runs] == [1, 0, 1]
    with h5py.File(copy, "r") as h:
        assert sorted(h["entry/detection_runs"]) == ["run_000", "run_001"]
    info = cli("info", copy).stdout
    assert "run_000: 1 on the stiffness (threshold_sigma 5, min_diameter_mm 3), stored" in info
    assert "run_001: 0 on the stiffness (threshold_sigma 1000" in info and "current: 1 on the stiffness" in info


def test_a_rebuilt_map_keeps_the_old_detections_as_a_run(copy):
    assert cli("map", copy, "--spacing-mm", "0.5").returncode == 0
    runs = scanfile.detection_runs(copy)
    assert [r["stored_by"] for r in runs] == ["palpation scan", "palpation map"]


def test_the_scans_picture_follows_a_stored_detection_and_not_a_trial(copy):
    picture = copy.with_suffix(".png")
    assert cli("show", copy, "--kind", "heatmap", "-o", picture).returncode == 0
    before = _digest(picture)
    assert cli("detect", copy, "--threshold-sigma", "1000").returncode == 0
    assert _digest(picture) == before   # a trial draws nothing
    r = cli("detect", copy, "--threshold-sigma", "1000", "--store")
    assert r.returncode == 0 and f"Map picture: {picture}" in r.stdout
    assert _digest(picture) != before


def test_store_on_a_file_without_a_map_says_why_and_exits_1(copy):
    with h5py.File(copy, "r+") as h:
        del h["entry/map"]
    before = _digest(copy)
    r = cli("detect", copy, "--store")
    line = one_line_error(r, code=1)
    assert "--store: the detections were not stored: the file has no map yet (palpation map builds it)" in line
    assert "inclusion(s)" in r.stdout   # what was found is printed all the same
    assert _digest(copy) == before


# -- resume: only real differences are named ----------------------------------------------

def test_the_resume_mismatch_names_only_real_differences():
    from palpation import config
    from palpation.runfile import config_diff
    ref = config.defaults().to_dict()
    raster = config.parse("", "file")
    adaptive = config.parse('[scan]\nstrategy = "adaptive"\n', "cfg")
    # [detect]'s two keys matter to an adaptive scan only: absent from the raster file's
    # comparable config, at their defaults in the adaptive one, they are no difference
    assert config_diff(raster.comparable(), adaptive.comparable(), ref) == [
        "scan.strategy: file has 'raster', config has 'adaptive'"]
    tuned = config.parse('[scan]\nstrategy = "adaptive"\n[detect]\nmin_diameter_mm = 5.0\n', "cfg")
    assert config_diff(raster.comparable(), tuned.comparable(), ref) == [
        "detect.min_diameter_mm: file has 3.0, config has 5.0", "scan.strategy: file has 'raster', config has 'adaptive'"]
    # without the defaults, the absent keys would be named (the old message)
    assert len(config_diff(raster.comparable(), adaptive.comparable())) == 3


def test_resume_with_another_strategy_names_that_alone(tmp_path):
    from tests.helpers import small_config
    out = tmp_path / "s.h5"
    assert cli("scan", small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 12"), "-o", out,
               "--no-plot").returncode == 1
    other = small_config(tmp_path, extra='[scan]\nstrategy = "adaptive"', name="adaptive.toml")
    line = one_line_error(cli("scan", other, "-o", out, "--resume", "--no-plot"))
    assert "cannot resume, the config differs: scan.strategy: file has 'raster', config has 'adaptive'" in line
    assert "detect." not in line and "<absent>" not in line


# -- a file that stands alone --------------------------------------------------------------

def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda n, o: out.__setitem__(n, (dict(o.attrs), o.dtype)) if isinstance(o, h5py.Dataset) else None)
    return out


@pytest.fixture(scope="module")
def imported(scanned, tmp_path_factory):
    d = tmp_path_factory.mktemp("imported")
    assert cli("export", scanned, "-o", d / "rec.csv").returncode == 0
    assert cli("import", "probing", d / "rec.csv", "-o", d / "imp.h5", "--no-plot").returncode == 0
    return d / "imp.h5"


@pytest.mark.parametrize("kind", ["scan", "import", "stored detections"])
def test_every_dataset_has_a_description_and_every_string_is_variable_length_utf8(kind, scanned, imported, copy):
    path = {"scan": scanned, "import": imported, "stored detections": copy}[kind]
    if kind == "stored detections":
        assert cli("detect", copy, "--threshold-sigma", "1000", "--store").returncode == 0
    sets = _datasets(path)
    if kind == "stored detections":
        assert "entry/detection_runs/run_000/snr" in sets
    bare = [n for n, (attrs, _) in sets.items() if not str(attrs.get("description", "")).strip()]
    assert bare == [], bare
    strings = {n: h5py.check_string_dtype(dt) for n, (_, dt) in sets.items() if h5py.check_string_dtype(dt)}
    assert {"entry/status", "entry/config", "entry/program_name"} <= set(strings)
    assert all(s.encoding == "utf-8" and s.length is None for s in strings.values()), strings
    with h5py.File(path, "r") as f:   # text without a decode: as NeXus readers and HDFView show it
        assert f["entry/status"].asstr()[()] == "complete"
        assert f["entry/inclusions/snr"].attrs["description"].startswith("each inclusion's matched-filter")
        assert f["entry/inclusions/parameters/min_diameter_mm"].attrs["units"] == "mm"


def test_the_file_keeps_the_config_that_ran_with_every_key_beside_the_users_text(scanned):
    from palpation import config
    with h5py.File(scanned, "r") as f:
        given = f["entry/config"].asstr()[()]
        resolved = f["entry/config_resolved"].asstr()[()]
    ran = config.parse(given, "given")
    assert len(resolved.splitlines()) > 2 * len(given.splitlines())   # every key, not only the user's
    assert config.parse(resolved, "resolved").to_dict() == ran.to_dict()   # the same config, read back
    for table, keys in ran.to_dict().items():
        if isinstance(keys, dict):
            for k in keys:
                assert f"\n{k} = " in resolved, (table, k)


def test_a_rejected_candidate_names_the_limit_and_its_value_depth_too(copy):
    d = json.loads(cli("detect", copy, "--json", "--candidates", "--threshold-sigma", "1000").stdout)
    (c,) = [c for c in d["candidates"] if c["snr"] > 100]   # the ball, now below an absurd threshold
    assert c["reason"] == f"below threshold_sigma: SNR {c['snr']:.1f} < 1000"
    text = cli("detect", copy, "--candidates", "--min-diameter-mm", "9").stdout
    assert f"depth {c['depth_mm']:.2f} mm: smaller than min_diameter_mm: {c['diameter_mm']:.2f} mm < 9 mm" in text


# -- honest progress --------------------------------------------------------------------

ADAPTIVE = '\n[scan]\nstrategy = "adaptive"\nbudget = 60\n[detect]\nmin_diameter_mm = 5.0\n'


def test_an_adaptive_progress_counts_probes_against_its_bound():
    import io

    from palpation.jobs import Progress
    t = [0.0]
    out = io.StringIO()
    bar = Progress(60, 0, out, 2.0, bound=True, clock=lambda: t[0])
    for k in range(1, 13):
        t[0] += 3.0
        bar.update(k, 0.25)
    line = out.getvalue().strip().splitlines()[-1]
    # 12 probes in 36 s: 3 s each, measured (past ten); the rest of the bound at that rate
    assert line.startswith("progress: 12 of at most 60 probes (20 %), 0.33 pt/s, ETA <= 0:02:24"), line
    plain = io.StringIO()
    Progress(60, 0, plain, 2.0, clock=lambda: 0.0).update(6, 0.25)
    assert "6/60 points (10 %)" in plain.getvalue() and "<=" not in plain.getvalue()


def _hms_s(text: str) -> int:
    h, m, s = (int(v) for v in text.split(":"))
    return 3600 * h + 60 * m + s


def test_the_dry_run_and_the_run_state_the_same_bounds(tmp_path):
    import re
    from tests.helpers import small_config
    cfg = small_config(tmp_path, extra=ADAPTIVE)
    dry = cli("scan", cfg, "--dry-run").stdout
    lo, hi = (int(v) for v in re.search(r"; (\d+) to (\d+) probes", dry).groups())
    t_dry = [_hms_s(v) for v in re.search(r"whole scan: (\S+) to (\S+) ", dry).groups()]
    assert "durations: the bench's (a real stage and load cells); on the simulated rig, [sim] time_scale = 0 " in dry
    r = cli("scan", cfg, "-o", tmp_path / "a.h5", "--no-plot")
    assert r.returncode == 0, r.stderr
    said = re.search(r"Scanning (\d+) to (\d+) more probes \(adaptive, of the 187-point lattice\) into \S+; "
                     r"predicted (\S+) to (\S+) of the bench's time", r.stderr)
    assert said, r.stderr
    assert (int(said[1]), int(said[2])) == (lo, hi) == (lo, 60)
    # the same rule; the run prices its first points only (it pays that at every start)
    for a, b in zip(t_dry, (_hms_s(said[3]), _hms_s(said[4]))):
        assert abs(a - b) <= 0.05 * a, (t_dry, said.groups())
    assert re.search(r"progress: \d+ of at most 60 probes", r.stderr)


def test_the_dry_run_says_what_time_scale_makes_of_its_durations(tmp_path):
    import re
    from tests.helpers import small_config
    dry = cli("scan", small_config(tmp_path, time_scale=0.5), "--dry-run").stdout
    bench = _hms_s(re.search(r"predicted duration (\S+) ", dry)[1])
    wall, of = (_hms_s(v) for v in re.search(r"time_scale = 0.5 takes about (\S+) of wall time for (\S+)", dry).groups())
    assert of == bench and abs(wall - bench / 2) <= 1


def test_a_scans_status_is_one_of_three_states():
    from maps.scanfile import Status
    assert Status.of("complete") is Status.COMPLETE and Status.of("running") is Status.RUNNING
    assert Status.of(Status.interrupted("terminated (SIGTERM)")) is Status.INTERRUPTED
    assert Status.interrupted("x") == "interrupted: x" and f"{Status.COMPLETE}" == "complete"
    with pytest.raises(ValueError):
        Status.of("finished")


def test_every_status_a_run_stores_is_a_state(copy, tmp_path):
    from maps.scanfile import Status
    from tests.helpers import small_config
    assert Status.of(maps.read_meta(copy)["status"]) is Status.COMPLETE
    out = tmp_path / "cut.h5"
    assert cli("scan", small_config(tmp_path, extra="[sim.faults]\nalarm_after_moves = 12"), "-o", out,
               "--no-plot").returncode == 1
    assert Status.of(maps.read_meta(out)["status"]) is Status.INTERRUPTED


# -- what was tuned stays tuned --------------------------------------------------------

def test_a_rebuilt_map_and_the_report_keep_the_stored_detections_parameters(copy):
    from matplotlib.text import Text

    from palpation.report import build_report
    assert cli("detect", copy, "--threshold-sigma", "1000", "--store").returncode == 0
    r = cli("map", copy)
    assert r.returncode == 0, r.stderr
    assert ("Detections found again with the parameters of palpation detect --threshold-sigma 1000 --store"
            in r.stdout) and "No inclusions detected." in r.stdout
    cur = scanfile.detection_runs(copy)[-1]
    assert cur["parameters"]["threshold_sigma"] == 1000 and cur["stored_by"].startswith("palpation map, with")
    assert "threshold_sigma 1000" in cli("map", copy).stdout   # and again: the chain holds
    head = next(t.get_text() for t in build_report(copy)[0].findobj(Text) if t.get_text().startswith("File:"))
    assert "threshold 1000 sigma" in head and "by palpation map, with the parameters of palpation detect" in head


def test_detect_config_gives_its_detect_section_only(copy, tmp_path):
    det = tmp_path / "det.toml"
    det.write_text("[detect]\nthreshold_sigma = 8.0\n")
    with_config = json.loads(cli("detect", copy, "--json", "--config", det).stdout)["parameters"]
    with_flag = json.loads(cli("detect", copy, "--json", "--threshold-sigma", "8").stdout)["parameters"]
    assert with_config == with_flag   # the file's [sample] thickness (layer_mm) and the rest stay its own


def test_a_dry_run_warns_of_a_region_beyond_the_simulated_sample(tmp_path):
    naive = tmp_path / "naive.toml"   # a smaller phantom, the default region left as it was
    naive.write_text("[sim.phantom]\nsize_mm = [40.0, 30.0, 10.0]\n[[sim.phantom.inclusions]]\n"
                     "center_mm = [20.0, 15.0]\ndiameter_mm = 6.0\ndepth_mm = 0.5\n")
    out = cli("scan", naive, "--dry-run").stdout
    assert ("warning: the scan region X 0 to 62 mm, Y 0 to 20 mm reaches beyond the simulated sample (X 0 to 40 mm, "
            "Y 0 to 30 mm, [sim.phantom] size_mm)") in out
    assert "warning" not in cli("scan", "--dry-run").stdout   # the demo's region is its strip


def test_a_mistyped_option_is_named_with_the_one_meant_and_its_commands_help(copy):
    line = one_line_error(cli("detect", copy, "--treshold-sigma", "8"))
    assert line == ("palpation: error: unrecognized arguments: --treshold-sigma 8 (did you mean --threshold-sigma?) "
                    "(see 'palpation detect --help')")
    assert "(see 'palpation import probing --help')" in one_line_error(cli("import", "probing", "x.csv", "--bogus"))


# -- the hostile run's findings -------------------------------------------------------------

def test_a_gap_in_the_runs_never_blocks_a_store_and_runs_read_in_number_order(copy):
    for _ in range(3):
        assert cli("detect", copy, "--store").returncode == 0
    with h5py.File(copy, "r+") as h:
        del h["entry/detection_runs/run_001"]                      # a gap
        h.copy(h["entry/detection_runs/run_000"], "entry/detection_runs/run_1000")   # and a run past 999
    assert cli("detect", copy, "--store", "--threshold-sigma", "9").returncode == 0
    names = [r["name"].rsplit("/", 1)[-1] for r in scanfile.detection_runs(copy)]
    assert names == ["run_000", "run_002", "run_1000", "run_1001", "inclusions"]


def test_info_reads_a_file_whose_earlier_run_is_damaged(copy):
    assert cli("detect", copy, "--store").returncode == 0
    with h5py.File(copy, "r+") as h:
        d = h["entry/detection_runs/run_000/center_mm"]
        d[0, 0] = d[0, 0] + 1.0   # its checksum no longer holds
    r = cli("info", copy)
    assert r.returncode == 0, r.stderr
    assert "the detection runs cannot be read (/entry/detection_runs/run_000/center_mm fails its checksum" in r.stdout


def test_compare_keeps_apart_what_the_other_scan_could_not_see(scanned, tmp_path):
    from maps.compare import compare_maps
    from maps.detect import Inclusion
    a = maps.load(scanned)
    inside, beyond = Inclusion((12.0, 9.0), 8.0, 1.0, 2.0, 50.0), Inclusion((40.0, 9.0), 8.0, 1.0, 2.0, 50.0)
    c = compare_maps(a, a, inclusions_a=[inside, beyond], inclusions_b=[inside])
    assert len(c.matches) == 1 and c.unmatched_a == [] and c.outside_a == [1]
    own = tmp_path / "a.png"
    f = tmp_path / "a.h5"
    f.write_bytes(scanned.read_bytes())
    assert cli("show", f, "--kind", "heatmap", "-o", own).returncode == 0   # the scan's own picture
    line = one_line_error(cli("compare", f, scanned, "-o", own))
    assert "is " in line and "own map picture; give the difference picture another name" in line


def test_a_profile_with_no_values_along_its_line_is_refused(scanned, tmp_path):
    row = tmp_path / "row.h5"
    from tests.helpers import small_config
    assert cli("scan", small_config(tmp_path, extra="[scan]\ny_mm = [9.0, 9.5]"), "-o", row, "--no-plot").returncode == 0
    line = one_line_error(cli("show", row, "--kind", "profile", "--x", "10", "-o", tmp_path / "p.png"))
    assert "--x 10: the map has one value along that line" in line and "one-row map" in line
    assert cli("show", row, "--kind", "profile", "--y", "9", "-o", tmp_path / "p.png").returncode == 0
    assert "report's name" in one_line_error(cli("report", scanned, "-o", ""))
