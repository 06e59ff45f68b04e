import os

# One BLAS/OpenMP thread per process, before numpy loads its library: the suite runs one
# pytest-xdist worker per core (-n auto), and each worker's (and each command process's)
# BLAS pool of a thread per core would oversubscribe the cores, and spinning BLAS threads
# slow the numerical tests (the scattered maps' Gaussian processes) several times over, the
# more so the more loaded the machine (test_import's rig records on 2 busy cores: 64 s with
# a thread per core, 24 s with one). The children the tests start (popen, the byte-flip
# workers) inherit it. A value set by hand is kept.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(20081217)


@pytest.fixture(autouse=True)
def _scripts_fully_used():
    """A scripted serial exchange the driver never made fails the test (see tests/scripted.py)."""
    from tests.scripted import ScriptedSerial
    ScriptedSerial.instances.clear()
    yield
    left = [(s, s.unused()) for s in ScriptedSerial.instances if s.unused() and not s.may_stop_early]
    ScriptedSerial.instances.clear()
    assert not left, f"exchanges the driver never made: {left[0][1]}"


@pytest.fixture(scope="module")
def scanned(tmp_path_factory, _small_scan_file):
    """The small test job scanned on the simulated rig: one file per test module (a
    module's tests may store detections in it; another module's never see them): a copy
    of the process's one scan of it."""
    import shutil
    d = tmp_path_factory.mktemp("scan")
    out = d / "s.h5"
    shutil.copyfile(_small_scan_file, out)
    return out


@pytest.fixture(scope="session")
def _small_scan_file(tmp_path_factory):
    """The small test job scanned once per test process (the simulated rig is seeded: every
    scan of that job gives this file's samples, map and detections)."""
    from tests.helpers import cli, small_config
    d = tmp_path_factory.mktemp("small-scan")
    out = d / "s.h5"
    r = cli("scan", small_config(d), "-o", out, "--no-plot")
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture
def small_scan(_small_scan_file):
    """``small_scan(path)``: a finished scan of the small test job (``small_config``'s, as
    ``palpation scan JOB -o PATH --no-plot`` leaves it) copied to ``path``, which is
    returned: for the tests that need such a file, not the scan that makes it."""
    import shutil

    def copy(path):
        shutil.copyfile(_small_scan_file, path)
        return path
    return copy
