"""``python -m tests.paused EVENT=N[,M...] ARGS...``: ``palpation ARGS`` in a process of
its own (as ``python -m palpation`` runs it) that stops itself (SIGSTOP) at exact points
of its work, so that a test signals it, kills it or looks at its file there, however
loaded the machine is: no sleep, no race between the test's look and the command's next
write (see ``tests.helpers.popen(..., pause=...)`` and ``stopped``).

EVENT:
  rows  N (M, ...) rows recorded by this run, the next about to be: the process stops on
        entering its (N+1)th ``Recorder.record`` (the N rows are in the file's journal,
        which another process reads; the next point is measured, not yet written)
  made  the Nth (Mth, ...) temporary file of an atomic write (``<name>.palpation-*.tmp``)
        has just been made: the process stops inside ``tempfile.mkstemp``, before the
        writer has its name
  h5    the Nth (Mth, ...) such temporary file is open in h5py for writing: the process
        stops as ``h5py.File`` returns it to its writer (a new scan file's, a rewrite's, an
        import's)
  open  the Nth (Mth, ...) HDF5 file the command opens, for reading or writing, is open:
        the process stops as ``h5py.File`` returns it (its libraries imported, its work
        begun)

The process stays stopped until it gets SIGCONT (or SIGKILL). A signal sent while it is
stopped is delivered when it continues, right where it stopped: inside the scan loop
before that row, inside the making or the writing of that temporary file.

Test code only: the command itself is the product's, unchanged.
"""
import os
import runpy
import signal
import sys
import tempfile


def _counter(at):
    seen = [0]

    def hit():
        if seen[0] in at:
            os.kill(os.getpid(), signal.SIGSTOP)
    return hit, seen


def main(argv):
    spec, args = argv[0], argv[1:]
    kind, _, counts = spec.partition("=")
    hit, seen = _counter({int(c) for c in counts.split(",")})
    if kind == "rows":
        from maps import scanfile
        record = scanfile.Recorder.record

        def recorded(self, *a, **kw):
            hit()            # before the row: signalled here, the N rows are all the run wrote
            seen[0] += 1
            return record(self, *a, **kw)
        scanfile.Recorder.record = recorded
    elif kind == "made":
        mkstemp = tempfile.mkstemp

        def made(*a, **kw):
            fd, name = mkstemp(*a, **kw)
            if ".palpation-" in os.path.basename(name):
                seen[0] += 1
                hit()
            return fd, name
        tempfile.mkstemp = made
    elif kind in ("h5", "open"):
        import h5py
        init = h5py.File.__init__

        def opened(self, name, mode="r", *a, **kw):
            init(self, name, mode, *a, **kw)
            if kind == "open" or (mode != "r" and ".palpation-" in os.path.basename(str(name))):
                seen[0] += 1
                hit()
        h5py.File.__init__ = opened
    else:
        raise SystemExit(f"tests.paused: unknown event {kind!r} (rows, made, h5, open)")
    sys.argv = ["palpation", *args]
    runpy.run_module("palpation", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main(sys.argv[1:])
