"""The ``palpation`` command line (argparse: in the standard library, and subcommands with
their own --help are all this CLI needs)."""
from __future__ import annotations

import argparse
import os
import sys

from .errors import BadInput, RunFailed
from .jobs import Terminate

PROG = "palpation"


class _Parser(argparse.ArgumentParser):
    """argparse with the project's one-line error: ``palpation: error: ...``, exit 2."""

    def error(self, message):
        raise BadInput(f"{message} (see '{self.prog} --help')")


def _floats(n: int, example: str):
    """An argparse type: ``n`` finite numbers separated by commas (or spaces)."""
    import math

    def parse(text):
        try:
            vals = [float(v) for v in text.replace(",", " ").split()]
        except ValueError:
            vals = []
        if len(vals) != n or not all(math.isfinite(v) for v in vals):
            count = {2: "two", 3: "three", 4: "four"}.get(n, str(n))
            raise argparse.ArgumentTypeError(f"expected {count} numbers like {example}, got {text!r}")
        return vals
    return parse


_floats3 = _floats(3, "1,0,0")


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = _Parser(prog=PROG, description="Stiffness mapping by intrinsic force sensing of a continuum robot.")
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    p.add_argument("--debug", action="store_true", help="show tracebacks and the device logs")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks and the device logs")

    def subcommands(parser, dest, **kw):
        """Subparsers whose every command also takes --debug."""
        group = parser.add_subparsers(dest=dest, parser_class=_Parser, **kw)
        add = group.add_parser
        group.add_parser = lambda name, **k: add(name, parents=[common], **k)
        return group

    sub = subcommands(p, "command", metavar="COMMAND")

    s = sub.add_parser("scan", help="run a scan job (no CONFIG: the built-in simulated demo)")
    s.add_argument("config", nargs="?", help="config TOML (default: the paper's setup, simulated)")
    s.add_argument("-o", "--output", help="scan file to write (default: scan.h5)")
    s.add_argument("--resume", action="store_true", help="complete an interrupted scan file")
    s.add_argument("--force", action="store_true", help="overwrite an existing output file")
    s.add_argument("--dry-run", action="store_true", help="plan and check only; nothing moves")
    s.add_argument("--no-plot", action="store_true", help="do not save the map picture")
    s.add_argument("--plot", metavar="PLAN.png", help="with --dry-run: draw the planned path")

    s = sub.add_parser("map", help="rebuild the map from a scan file's samples")
    s.add_argument("scan", help="scan file (HDF5)")
    s.add_argument("--spacing-mm", type=float, help="map grid spacing, mm (default from the file's config)")
    s.add_argument("--smoothing", type=float, help="spline smoothing (default: from the measured noise)")
    s.add_argument("-o", "--output", metavar="NEW.h5", help="write a copy of the scan file with the new map (and its "
                                                            "picture, NEW.png) instead; the scan file is not changed")
    s.add_argument("--force", action="store_true", help="with -o: overwrite an existing NEW.h5")

    s = sub.add_parser("detect", help="detect inclusions again (re-tune without rescanning); --store keeps them")
    s.add_argument("scan", nargs="+", metavar="SCAN.h5", help="scan file(s) (HDF5), each in turn")
    s.add_argument("--summary", metavar="SUMMARY.csv", help="also write one row per scan file (its outcome, points, "
                                                           "background, noise, detections, score) to this CSV")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--config", help="config TOML whose [detect] to use (default: the file's own)")
    s.add_argument("--threshold-sigma", type=float, metavar="X", help="significance an inclusion needs, sigmas")
    s.add_argument("--min-diameter-mm", type=float, metavar="D", help="smallest fitted diameter of an inclusion, mm")
    s.add_argument("--candidates", action="store_true", help="also list the peaks not reported, with their SNR")
    s.add_argument("--signal", choices=["stiffness", "modulus"], default=None,
                   help="detect on the stiffness map or on the Hertz modulus map (default [detect] signal)")
    s.add_argument("--store", action="store_true",
                   help="store these detections as the file's own (the earlier ones are kept as a run of "
                        "/entry/detection_runs); without it, a trial: the file is not changed")

    s = sub.add_parser("show", help="plot a scan file")
    s.add_argument("scan", help="scan file (HDF5)")
    s.add_argument("-o", "--output", help="PNG to write (default: SCAN_<kind>.png)")
    s.add_argument("--kind", choices=["surface", "heatmap", "std", "profile", "path", "height", "overlay"],
                   default="surface",
                   help="surface: Fig. 15; heatmap: map and detections; std: the map's standard deviation; "
                        "profile: the map along one line (--x or --y) with its +-2 std band; path: the scan path; "
                        "height: the measured surface height less its fitted plane, um (surface search); overlay: "
                        "the stiffness contours on a photo of the sample (--photo, --photo-extent-mm)")
    s.add_argument("--signal", choices=["stiffness", "modulus"], default=None,
                   help="with --kind surface, heatmap, std, profile or overlay: the map drawn, the stiffness or the "
                        "Hertz modulus (default: what the stored detections were found in, else [detect] signal)")
    s.add_argument("--points", action="store_true",
                   help="with --kind heatmap, std, height or profile: mark the measured probes (usable: dots; "
                        "left out of the map: red crosses; a profile: the values within half a step of its line)")
    s.add_argument("--x", type=float, metavar="X", help="with --kind profile: the line X = X mm (along Y)")
    s.add_argument("--y", type=float, metavar="Y", help="with --kind profile: the line Y = Y mm (along X)")
    s.add_argument("--absolute", action="store_true",
                   help="with --kind height: the stage Z of the surface itself, mm, not its departure from the plane")
    s.add_argument("--photo", metavar="IMAGE", help="with --kind overlay: a photo of the sample (PNG or JPEG)")
    s.add_argument("--photo-extent-mm", type=_floats(4, "0,62,0,20"), metavar="X0,X1,Y0,Y1",
                   help="with --kind overlay: the stage X, Y (mm) of the photo's left, right, bottom, top edges")

    s = sub.add_parser("watch", help="live view of a scan: a window, or a PNG rewritten as points land")
    s.add_argument("scan", help="scan file (HDF5), running or finished")
    s.add_argument("-o", "--output", metavar="OUT.png",
                   help="picture rewritten at each refresh (default without a display: SCAN_watch.png)")
    s.add_argument("--interval", type=float, default=5.0, metavar="S", help="seconds between refreshes (default 5)")
    s.add_argument("--no-window", action="store_true", help="never open a window, even with a display")

    s = sub.add_parser("analyze", help="sensibility analysis of a configuration (Table III, Fig. 6)")
    s.add_argument("--theta-l", type=float, required=True, metavar="DEG", help="theta_L, degrees (90 = straight)")
    s.add_argument("--delta", type=float, required=True, metavar="DEG", help="delta, degrees")
    s.add_argument("--length-mm", type=float, default=None, help="backbone length L, mm (default 50, Table II)")
    s.add_argument("--normal", type=_floats3, default=None, metavar="X,Y,Z",
                   help="a surface normal in BDS: report how well its force is sensed")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--plot", metavar="OUT.png", help="save the Fig. 6 picture")

    s = sub.add_parser("calibrate", help="calibration and validation")
    csub = subcommands(s, "what", metavar="WHAT", required=True)
    c = csub.add_parser("kinematics", help="fit the eq (32) correction from desired/actual theta_L")
    c.add_argument("data", help="CSV with columns desired_deg,actual_deg")
    c.add_argument("--json", action="store_true")
    c.add_argument("--plot", metavar="OUT.png", help="save the Fig. 10 picture")
    c = csub.add_parser("loadcells", help="tare and per-channel gain from a known weight")
    c.add_argument("config", nargs="?", help="config TOML (default: simulated rig)")
    c.add_argument("--mass-g", type=float, default=50.0, help="the known weight, grams (default 50)")
    c.add_argument("--yes", action="store_true", help="do not wait for Enter between steps")
    c = csub.add_parser("forces", help="Experiment I: force sensing against known weights")
    c.add_argument("data", nargs="?", help="CSV of theta_l_deg,delta_deg,fx_n,fy_n,fz_n,tau1_n,tau2_n,tau3_n")
    c.add_argument("--sim", action="store_true", help="run the paper's protocol on the simulated rig (one of its three configurations a stand-in)")
    c.add_argument("--config", help="config TOML whose [robot] (and [sim]) to use (default: the paper's)")
    c.add_argument("--seed", type=int, default=0, help="simulation seed (with --sim)")
    c.add_argument("--json", action="store_true")
    c.add_argument("--plot", metavar="OUT.png", help="save the Fig. 13 picture")

    s = sub.add_parser("hardware", help="hardware checks")
    hsub = subcommands(s, "what", metavar="WHAT", required=True)
    h = hsub.add_parser("check", help="connect the configured stage and load cells and report")
    h.add_argument("config", nargs="?", help="config TOML (default: simulated rig)")

    s = sub.add_parser("import", help="make a scan file from another robot's probing records")
    isub = s.add_subparsers(dest="what", metavar="KIND", required=True)
    i = isub.add_parser("probing", help="force-depth records: point,x_mm,y_mm,z_mm,nx,ny,nz,fx_n,fy_n,fz_n")
    i.add_argument("data", help="long-format CSV, one row per depth step of each probed point")
    i.add_argument("-o", "--output", help="scan file to write (default: DATA with .h5)")
    i.add_argument("--config", help="config TOML whose [map] and [detect] to use (default: the built-in ones)")
    i.add_argument("--force", action="store_true", help="overwrite an existing output file")
    i.add_argument("--force-sign", choices=["auto", "plus", "minus"], default="auto",
                   help="normal force = f.n (plus: the tissue's push on the probe) or -f.n (minus: the probe's "
                        "push); default: the one under which the force rises with depth")
    i.add_argument("--min-contact-steps", type=int, default=3, metavar="N",
                   help="steps in contact a stiffness needs (default 3); fewer: the point is flagged unfit")
    i.add_argument("--tip-radius-mm", type=float, metavar="R",
                   help="radius of the probe's spherical tip, mm, for the Hertz modulus (default [probe] tip_radius_mm)")
    i.add_argument("--poisson", type=float, metavar="NU",
                   help="the sample's Poisson ratio for the Hertz modulus (default [probe] poisson_ratio, 0.5)")
    i.add_argument("--no-plot", action="store_true", help="do not save the map picture")

    i = isub.add_parser("sliding", help="continuous-palpation records: t_s,x_mm,y_mm,z_mm,fx_n,fy_n,fz_n[,nx,ny,nz]")
    i.add_argument("data", help="CSV, one row per reading of a probe sliding and indenting (the force on the probe "
                                "from the sample, in the positions' frame)")
    i.add_argument("-o", "--output", help="scan file to write (default: DATA with .h5)")
    i.add_argument("--config", help="config TOML whose [map] and [detect] to use (default: the built-in ones)")
    i.add_argument("--force", action="store_true", help="overwrite an existing output file")
    i.add_argument("--no-plot", action="store_true", help="do not save the map picture")

    s = sub.add_parser("export", help="write a scan file as CSV: its force-depth records (-o) or one row per point (--csv)")
    s.add_argument("scan", nargs="+", metavar="SCAN.h5", help="scan file(s) (HDF5), each in turn")
    s.add_argument("-o", "--output", metavar="OUT.csv", help="the long force-depth probing CSV to write "
                                                            "(the format 'import probing' reads); {stem} in the name "
                                                            "is each scan file's name without .h5")
    s.add_argument("--csv", metavar="OUT.csv", help="one row per probed point to write (plan order; units in the "
                                                   "column names); {stem} as for -o")
    s.add_argument("--force", action="store_true", help="overwrite an existing CSV")
    s.add_argument("--summary", metavar="SUMMARY.csv", help="also write one row per scan file (its outcome, points, "
                                                           "background, noise, detections, score) to this CSV")

    s = sub.add_parser("compare", help="two scans of one sample: the difference map B - A on their common region, "
                                       "and their detections matched")
    s.add_argument("a", metavar="A.h5", help="the reference scan file")
    s.add_argument("b", metavar="B.h5", help="the scan file compared with it (B - A)")
    s.add_argument("-o", "--output", metavar="DIFF.png", help="draw the difference map (- for standard output)")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--gate-mm", type=float, metavar="D", help="the largest centre distance of a match, mm (default: the "
                                                              "larger of 3 mm and the larger ball's radius)")

    s = sub.add_parser("report", help="a PDF for a lab notebook: the run, config, map, detections table, plan and path, surfaces")
    s.add_argument("scan", help="scan file (HDF5)")
    s.add_argument("-o", "--output", metavar="REPORT.pdf", help="PDF to write (default: SCAN_report.pdf)")

    sub.add_parser("config", help="print the default config as commented TOML")

    s = sub.add_parser("info", help="summary of a scan file")
    s.add_argument("scan", nargs="+", metavar="SCAN.h5", help="scan file(s) (HDF5), each in turn")
    s.add_argument("--summary", metavar="SUMMARY.csv", help="also write one row per scan file (its outcome, points, "
                                                           "background, noise, detections, score) to this CSV")
    return p


def _unrecognized(parser, args, extra) -> str:
    """argparse's "unrecognized arguments", with the option meant when one is close, and
    the help of the command given (not the top level's)."""
    import difflib
    words = [w for w in (getattr(args, "command", None), getattr(args, "what", None)) if w]
    sub = parser
    for w in words:   # the (sub)command's own parser
        action = next((a for a in sub._actions if isinstance(a, argparse._SubParsersAction)), None)
        if action is None or w not in action.choices:
            break
        sub = action.choices[w]
    options = [s for a in sub._actions for s in a.option_strings if s.startswith("--")]
    hint = ""
    for e in extra:
        close = difflib.get_close_matches(e.split("=", 1)[0], options, n=1) if e.startswith("-") else []
        if close:
            hint = f" (did you mean {close[0]}?)"
            break
    return f"unrecognized arguments: {' '.join(extra)}{hint} (see '{sub.prog} --help')"


def _dispatch(args) -> int:
    """Run the command with SIGTERM and Ctrl+C as exceptions (every command cleans up the
    same way for both); a signal whose exception Python swallowed (in a __del__) still
    ends the command as interrupted."""
    from . import commands
    from .jobs import signals_as_exceptions

    handler = getattr(commands, f"cmd_{args.command}")
    with signals_as_exceptions() as term:
        try:
            code = handler(args) or 0
        except Exception:
            term.check()   # a signal that surfaced as another error (h5py wraps what it meets) is the signal
            raise
        term.check_lost()   # one Python swallowed; one the command caught was its to act on
    return code


def _warn(message, category, filename, lineno, file=None, line=None):
    """Warnings reach the user as one line each, like errors."""
    print(f"{PROG}: warning: {message}", file=sys.stderr)


#: options whose value is a comma-separated vector that may start with a minus sign
_VECTOR_OPTIONS = ("--normal", "--photo-extent-mm")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _join_negative_vectors(argv):
    """``--normal -1,0,0`` and ``--normal -1 0 0`` as ``--normal=-1,0,0`` (and
    ``--photo-extent-mm -4,66,-4,24`` likewise): argparse takes a value that starts with
    '-' (and is not one plain number) for an option, and one value only."""
    out, i = [], 0
    while i < len(argv):
        a = argv[i]
        if a in _VECTOR_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-") and "," in argv[i + 1]:
            out.append(f"{a}={argv[i + 1]}")
            i += 2
            continue
        if a == "--normal" and i + 3 < len(argv) and all(_is_number(v) for v in argv[i + 1:i + 4]):
            out.append(f"{a}={','.join(argv[i + 1:i + 4])}")
            i += 4
            continue
        out.append(a)
        i += 1
    return out


def main(argv=None) -> int:
    """``palpation ARGV...``: the exit code (0 done, 1 failed, 2 bad input). Callable from
    Python as from the shell: the warnings' display it sets is undone on return."""
    import warnings

    with warnings.catch_warnings():   # restores warnings.showwarning and the filters on return
        return _main(argv)


def _main(argv) -> int:
    import warnings

    argv = _join_negative_vectors(sys.argv[1:] if argv is None else list(argv))
    debug = "--debug" in argv
    if not debug:
        warnings.showwarning = _warn
    if debug:   # with --debug, also every recovery of the serial lines and every device exchange
        import logging
        logging.basicConfig(level=logging.DEBUG, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        parser = build_parser()
        args, extra = parser.parse_known_args(argv)
        if extra:
            raise BadInput(_unrecognized(parser, args, extra))
        if args.command is None:
            parser.print_help()
            return 2
        return _dispatch(args)
    except (BadInput, RunFailed) as exc:
        if debug:
            raise
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{PROG}: error: interrupted by Ctrl+C; nothing half-written is left", file=sys.stderr)
        return 1
    except Terminate:
        if debug:
            raise
        print(f"{PROG}: error: terminated (SIGTERM); nothing half-written is left", file=sys.stderr)
        return 1
    except BrokenPipeError:   # the reader left (| head): quietly, and no second error at exit's flush
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
        except (OSError, ValueError, AttributeError):   # a stdout without a descriptor (in-process)
            pass
        return 1
    except Exception as exc:  # a bug: still one line, but say how to see it
        if debug:
            raise
        print(f"{PROG}: error: internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1
