"""Every command as safe as scan: what a file holds is checked on every read path,
outputs follow one policy, signals stop every command cleanly, and a full disk or an odd
lock path is one line."""
import os
import signal

import h5py
import numpy as np

import maps
from maps import scanfile
from tests.helpers import cli, one_line_error, popen, small_config
from tests.test_data_safety import measured, wait_for
from tests.test_import import _ramp_csv


def _imported(tmp_path):
    out = tmp_path / "imp.h5"
    r = cli("import", "probing", _ramp_csv(tmp_path), "-o", out, "--no-plot")
    assert r.returncode == 0, r.stderr
    return out


# -- item 2: data integrity on every read path ---------------------------------------------------

def test_a_flipped_byte_in_the_imported_records_is_a_damaged_file_not_a_number(tmp_path):
    out = _imported(tmp_path)
    with h5py.File(out, "r+") as f:    # raw data: no HDF5 checksum, ours (@crc32)
        f["entry/samples/probe_position"][0, 0, 1] = 196608.0
    csv = tmp_path / "back.csv"
    line = one_line_error(cli("export", out, "-o", csv))
    assert "/entry/samples/probe_position fails its checksum: the file is damaged" in line
    assert not csv.exists()


def test_a_point_id_that_is_not_utf8_is_a_damaged_file(tmp_path):
    out = _imported(tmp_path)
    with h5py.File(out, "r+") as f:
        ids = f["entry/samples/point_id"][...]
        ids[2] = b"\xffbad"
        del f["entry/samples/point_id"]
        ds = f["entry/samples"].create_dataset("point_id", data=ids)
        ds.attrs["crc32"] = np.uint32(scanfile._crc_of(ids))   # checksummed as written: the bytes are the fault
    line = one_line_error(cli("export", out, "-o", tmp_path / "b.csv"))
    assert "/entry/samples/point_id row 2 is not UTF-8 (" in line and line.endswith("the file is damaged")


def test_a_csv_byte_that_is_not_utf8_is_one_line_naming_the_line(tmp_path):
    src = _ramp_csv(tmp_path)
    raw = src.read_bytes().splitlines(keepends=True)
    raw[3] = b"p\xff" + raw[3][2:]
    src.write_bytes(b"".join(raw))
    line = one_line_error(cli("import", "probing", src, "-o", tmp_path / "x.h5", "--no-plot"))
    assert f"{src}: is not UTF-8 text (line 4, byte " in line
    assert not (tmp_path / "x.h5").exists()


def test_a_replaced_scan_file_is_recovered_under_a_free_name(tmp_path):
    cfg = small_config(tmp_path, time_scale=0.02)
    out = tmp_path / "d.h5"
    taken = [tmp_path / "d.recovered.h5", tmp_path / "d.recovered-1.h5"]
    for t in taken:
        t.write_bytes(b"someone's file")
    p = popen("scan", cfg, "-o", out, "--no-plot")
    wait_for(lambda: measured(out) >= 5)
    other = tmp_path / "other"
    other.write_bytes(b"not the scan")
    os.replace(other, out)             # the scan's inode is unlinked; a new file has the name
    _, err = p.communicate(timeout=120)
    assert p.returncode == 1, err
    dest = tmp_path / "d.recovered-2.h5"
    line = err.strip().splitlines()[-1]
    n = measured(dest)
    assert n >= 5 and f"its {n} finished points are restored to {dest}" in line
    assert [t.read_bytes() for t in taken] == [b"someone's file"] * 2 and out.read_bytes() == b"not the scan"
    assert maps.read_samples(dest).done.sum() == n


def test_a_record_from_a_pipe_is_read_whole_once(tmp_path):
    """``import probing <(cat rec.csv)``: a stream's bytes come once; none is lost to a sniff."""
    src = _ramp_csv(tmp_path)
    fifo = tmp_path / "rec.fifo"
    os.mkfifo(fifo)
    feeder = popen_cat(src, fifo)
    r = cli("import", "probing", fifo, "-o", tmp_path / "piped.h5", "--no-plot", timeout=60)
    feeder.wait(timeout=30)
    assert r.returncode == 0, r.stderr
    direct = _imported(tmp_path)
    np.testing.assert_array_equal(maps.read_samples(tmp_path / "piped.h5").stiffness, maps.read_samples(direct).stiffness)


def popen_cat(src, fifo):
    import subprocess
    return subprocess.Popen(["sh", "-c", f"cat '{src}' > '{fifo}'"])
