"""What the command handlers share: scan-file errors as bad input, pictures checked
before any work and written with one-line errors, the detections table (with the score
of a simulated scan), and words for the console."""
from __future__ import annotations

import math
import sys

from ..errors import BadInput, RunFailed
from ..stored import scanned_region


def scan_errors(fn):
    """Turn a ScanFileError (bad file) into BadInput (exit 2)."""
    import functools

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        from maps import ScanFileError
        try:
            return fn(*a, **kw)
        except ScanFileError as exc:
            raise BadInput(str(exc)) from None
    return wrapper


def checked_picture(path, default_format=".png"):
    """Check a picture's path before any work (BadInput, one line, when it cannot be written)."""
    from maps.plots import check_picture_path
    try:
        check_picture_path(path, default_format)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    return path


def drawing(path):
    """A context in which a failed write of the picture ``path`` is one line (exit 2)."""
    import contextlib

    @contextlib.contextmanager
    def guard():
        try:
            yield
        except BrokenPipeError:
            raise
        except OSError as exc:
            import errno

            from maps.scanfile import write_hint
            # a path the user can fix is bad input; a full disk or a failing device is a failed run
            err = BadInput if exc.errno in (errno.EACCES, errno.EPERM, errno.ENOENT, errno.EISDIR) else RunFailed
            raise err(f"{path}: cannot write the picture ({exc.strerror or exc}); {write_hint(exc)}") from None
        except ValueError as exc:   # the path changed under us (check_picture_path again)
            if str(path) in str(exc):
                raise BadInput(str(exc)) from None
            raise
    return guard()


def print_detections(found, path, *, candidates=False, ran=False):
    """Print detections (a DetectionResult or a list of Inclusion) and, for a
    simulated scan, the score naming each missed ball and each false detection.
    ``ran``: the detector has just run (the map's note of an earlier attempt is stale)."""
    import maps
    from maps import read_meta
    why = None   # why the detector could not run, when it could not
    if not len(found):
        why = None if ran or not read_meta(path)["has_map"] else maps.load(path).metadata.get("no_detection")
        print("No inclusions detected." if why is None else f"No detection: {why}.")
    else:
        modulus = any(math.isfinite(i.peak_kpa) for i in found)
        print(f"{len(found)} inclusion(s)" + (" (found on the Hertz modulus map; contrast of the modulus):" if modulus
                                              else ":"))
        print("   #   x (mm)   y (mm)   diameter (mm)     depth (mm)   peak (N/mm)  contrast  area (mm^2)    SNR"
              + ("  peak (kPa)" if modulus else ""))
        for k, i in enumerate(found):
            print(f"  {k + 1:>2} {i.center_mm[0]:8.2f} {i.center_mm[1]:8.2f} {plus_minus(i.diameter_mm, i.diameter_std_mm):>15} "
                  f"{plus_minus(i.depth_mm, i.depth_std_mm):>14} {i.peak_n_per_mm:13.3f} {i.contrast:9.2f} {i.area_mm2:12.1f} "
                  f"{i.snr:6.1f}" + (f" {i.peak_kpa:11.4g}" if modulus else ""))
    if candidates:
        cands = getattr(found, "candidates", [])
        print(f"{len(cands)} candidate(s) not reported:" if cands else "No other candidates.")
        for c in cands:
            d = "-" if not math.isfinite(c.diameter_mm) else f"{c.diameter_mm:.1f} mm"
            z = "-" if not math.isfinite(c.depth_mm) else f"{c.depth_mm:.2f} mm"
            print(f"      ({c.center_mm[0]:.2f}, {c.center_mm[1]:.2f}) mm  SNR {c.snr:5.1f}  diameter {d}  depth {z}: "
                  f"{c.reason}")
    meta = read_meta(path)
    if meta["sim"] and why is None:   # no score for a detection that was not run
        from maps import score
        sc = score(found, meta["sim"]["inclusions"], region=scanned_region(path))
        ce = "n/a" if sc["mean_center_error_mm"] is None else f"{sc['mean_center_error_mm']:.2f} mm"
        de = "n/a" if sc["mean_diameter_error_mm"] is None else f"{sc['mean_diameter_error_mm']:+.2f} mm"
        rc = "n/a" if sc["recall"] is None else f"{sc['recall']:.2f}"
        pr = "n/a" if sc["precision"] is None else f"{sc['precision']:.2f}"
        out = f" ({sc['outside']} true ball(s) outside the scanned area not counted)" if sc["outside"] else ""
        print(f"Against the simulation truth: recall {rc}, precision {pr}, "
              f"mean centre error {ce}, mean diameter error {de}{out}")
        for t in sc["missed"]:
            print(f"  missed: the {t['diameter_mm']:g} mm ball at ({t['center_mm'][0]:g}, {t['center_mm'][1]:g}) mm, "
                  f"{t.get('depth_mm', float('nan')):g} mm deep")
        for f_ in sc["false"]:
            print(f"  false detection #{f_['detection'] + 1}: {f_['diameter_mm']:.1f} mm at "
                  f"({f_['center_mm'][0]:.2f}, {f_['center_mm'][1]:.2f}) mm")


def plus_minus(v, s):
    if not math.isfinite(v):
        return "-"
    return f"{v:.2f} +/- {s:.2f}" if math.isfinite(s) else f"{v:.2f}"


def stem(path) -> str:
    from pathlib import Path
    return Path(path).stem


def said(out, text: str):
    """What was written, on stdout, or on stderr when the output itself went to a stream
    (``-``, /dev/stdout): the message never lands inside the data."""
    from maps import outputs
    try:
        stream = outputs.kind(out) != "file"
    except outputs.OutputError:
        stream = True
    print(text, file=sys.stderr if stream else sys.stdout)
