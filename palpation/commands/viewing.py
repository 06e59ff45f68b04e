"""The commands that read scan files: ``compare``, ``show``, ``report``, ``info`` and
``export``."""
from __future__ import annotations

import json
import math
import sys

import numpy as np

from ..batch import STDOUT_NAMES, each_file as _each_file, summary_row as _summary_row
from ..errors import BadInput
from ..stored import file_config, plan_boxes, relaxation_summary
from .common import checked_picture, drawing, said, scan_errors, stem


def not_an_input(out, inputs: dict):
    """BadInput when the output ``out`` is one of the command's ``inputs`` (a descriptor
    or standard output opened on it too: ``maps.outputs.refuse_inputs``)."""
    from maps import outputs
    try:
        outputs.refuse_inputs(out, inputs)
    except outputs.OutputError as exc:
        raise BadInput(str(exc)) from None


#: the narrowest photo an overlay draws, mm (a narrower span is a typing error, and
#: matplotlib refuses the aspect of a vanishing one)
MIN_PHOTO_MM = 0.001
#: the kinds ``show --points`` marks the probes on (a plan view or a profile)
POINTS_KINDS = ("heatmap", "std", "height", "profile")
#: the most detection runs ``info`` lists (the latest)
INFO_RUNS = 10
#: what an export's output name holds in place of each scan file's stem
STEM = "{stem}"


def shown_detections(path, m):
    """(the detections of scan file ``path``'s map ``m``, where they came from), as
    ``analysis.file_detections`` finds them."""
    from ..analysis import file_detections
    d = file_detections(path, m)
    if d.source == "stored":
        return d.found, "stored in the file"
    if d.source == "detected":
        return list(d.found), "detected now: the file stores none (as report detects)"
    return [], f"none: the file stores none and the detector cannot run ({d.reason})"   # said, not parsed


@scan_errors
def cmd_compare(args):
    """B - A on the two maps' common region, and their detections matched: the
    computation is ``maps.compare.compare_maps``; this prints and draws it."""
    from pathlib import Path

    import maps
    from maps import compare, outputs, plots

    out = args.output
    to_stream = False
    if out is not None:
        if not out.strip():
            raise BadInput("-o/--output is empty: give the difference picture's name, such as diff.png")
        if args.json and out in STDOUT_NAMES:
            raise BadInput(f"-o {out} and --json would both write standard output; give the picture a file name")
        checked_picture(out)
        not_an_input(out, {"A": args.a, "B": args.b})
        for scan in (args.a, args.b):   # a scan's own map picture (which detect --store redraws) stays its own
            own = Path(scan).with_suffix(".png")
            if outputs.kind(out) == "file" and own.exists() and outputs.same_file(out, own):
                raise BadInput(f"-o {out}: is {scan}'s own map picture; give the difference picture another name, "
                               "such as diff.png")
        to_stream = outputs.kind(out) != "file"
    if args.gate_mm is not None and not (math.isfinite(args.gate_mm) and args.gate_mm > 0):
        raise BadInput(f"--gate-mm must be a positive distance in mm, got {args.gate_mm}")
    loaded = []
    for path in (args.a, args.b):
        m = maps.load(path)
        if plots.is_line(m):
            raise BadInput(f"{path}: is a line scan (a map of one {'row' if m.stiffness.shape[0] == 1 else 'column'}); "
                           "compare needs two maps of an area")
        loaded.append((m, *shown_detections(path, m)))
    (ma, ia, how_a), (mb, ib, how_b) = loaded
    try:
        c = compare.compare_maps(ma, mb, inclusions_a=ia, inclusions_b=ib, gate_mm=args.gate_mm, names=(args.a, args.b))
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    if out is not None:
        with drawing(out):
            plots.plot_difference(c, out, names=(Path(args.a).name, Path(args.b).name), axes=plots.SURFACE_AXES if ma.metadata.get("coordinates") == "surface" else None)
    if args.json:
        d = {"a": str(args.a), "b": str(args.b), "detections_a": how_a, "detections_b": how_b,
             "map_source_a": ma.metadata.get("map_source"), "map_source_b": mb.metadata.get("map_source"),
             "gate": ("--gate-mm" if args.gate_mm is not None else
                      f"per pair, the larger of {compare.MIN_GATE_MM:g} mm and the larger ball's radius")}
        d.update(c.to_dict())
        d["picture"] = out
        print(json.dumps(d))
        return 0
    stream = sys.stderr if to_stream else sys.stdout
    for line in _comparison_lines(c, args, (ma, how_a), (mb, how_b)):
        print(line, file=stream)
    if out is not None:
        print(f"Difference picture: {out}", file=stream)
    return 0


def _comparison_lines(c, args, a, b) -> list[str]:
    """The comparison ``c`` of ``args.b`` against ``args.a`` for a reader."""
    from maps import compare

    u = c.unit
    x0, x1, y0, y1 = c.region_mm
    lines = [f"{args.b} - {args.a} ({'Hertz modulus' if u == 'kPa' else 'stiffness'}, {u})"]
    for name, (m, _) in ((args.a, a), (args.b, b)):
        if m.metadata.get("map_source") == "samples":
            lines.append(f"  {name}: no map stored; built from its samples (not written back)")
    lines += [f"  common region: X {x0:g}..{x1:g} mm, Y {y0:g}..{y1:g} mm; {c.pixels} pixels measured in both "
              f"(on {args.a}'s grid, {len(c.x)} x {len(c.y)} at {c.spacing_mm:.3g} mm)",
              f"  difference: mean {c.mean_difference:+.4g} {u}, rms {c.rms_difference:.4g} {u}"]
    if c.within_share is None:
        lines.append(f"  within the uncertainty: not known ({c.uncertainty})")
    else:
        lines.append(f"  within the uncertainty: {100 * c.within_share:.1f} % of the pixels have |B - A| <= "
                     f"{c.k:g} sqrt(sA^2 + sB^2), with {c.uncertainty}")
    lines += [f"  note: {n}" for n in c.notes]
    lines.append(f"  detections: {len(c.inclusions_a)} in {args.a} ({a[1]}), {len(c.inclusions_b)} in {args.b} ({b[1]})")
    gate = (f"{args.gate_mm:g} mm (--gate-mm)" if args.gate_mm is not None else
            f"the larger of {compare.MIN_GATE_MM:g} mm and the larger ball's radius")
    if c.matches:
        lines.append(f"  {len(c.matches)} matched one to one (centre distance within {gate}):")
        lines.append("      A#   B#   dx (mm)   dy (mm)   distance (mm)   diameter B - A (mm)")
        for m in c.matches:
            dd = "-" if not math.isfinite(m.diameter_difference_mm) else f"{m.diameter_difference_mm:+.2f}"
            lines.append(f"    {m.a + 1:>4} {m.b + 1:>4} {m.dx_mm:+9.2f} {m.dy_mm:+9.2f} {m.distance_mm:15.2f} {dd:>21}")
    elif c.inclusions_a and c.inclusions_b:
        lines.append(f"  no detection matched (none within {gate} of one in the other)")
    for name, incs, idx, out in ((args.a, c.inclusions_a, c.unmatched_a, c.outside_a),
                                 (args.b, c.inclusions_b, c.unmatched_b, c.outside_b)):
        for what, ids in (("unmatched in", idx), ("outside the common region, in", out)):
            for i in ids:
                inc = incs[i]
                lines.append(f"  {what} {name}: #{i + 1}, {inc.diameter_mm:.1f} mm at "
                             f"({inc.center_mm[0]:.2f}, {inc.center_mm[1]:.2f}) mm")
    return lines


@scan_errors
def cmd_show(args):
    from pathlib import Path

    import maps
    from maps import plots

    out = Path(args.output) if args.output else Path(args.scan).with_name(Path(args.scan).stem + f"_{args.kind}.png")
    if args.kind == "overlay":
        if args.photo is None or args.photo_extent_mm is None:
            raise BadInput("--kind overlay needs --photo IMAGE and --photo-extent-mm X0,X1,Y0,Y1 (the stage X, Y "
                           "in mm of the photo's left, right, bottom and top edges)")
        from ..config import MAX_MM
        x0, x1, y0, y1 = args.photo_extent_mm
        got = ','.join(f'{v:g}' for v in args.photo_extent_mm)
        if not all(abs(v) <= MAX_MM for v in args.photo_extent_mm):
            # a finite but absurd edge overflows the photo's span (1e308 - -1e308 = inf)
            raise BadInput(f"--photo-extent-mm must be X0,X1,Y0,Y1 within +/-{MAX_MM:g} mm, got {got}")
        if not (x1 > x0 and y1 > y0):
            raise BadInput(f"--photo-extent-mm must be X0,X1,Y0,Y1 with X1 > X0 and Y1 > Y0, got {got}")
        if not (x1 - x0 >= MIN_PHOTO_MM and y1 - y0 >= MIN_PHOTO_MM):
            raise BadInput(f"--photo-extent-mm must span at least {MIN_PHOTO_MM:g} mm in X and in Y, got {got}")
        try:
            args.photo_image = plots.read_photo(args.photo)
        except ValueError as exc:
            raise BadInput(f"--photo: {exc}") from None
    elif args.photo is not None or args.photo_extent_mm is not None:
        raise BadInput(f"--photo and --photo-extent-mm are for --kind overlay, not --kind {args.kind}")
    _check_show_flags(args)
    checked_picture(out)
    not_an_input(out, {"the scan file": args.scan, "the photo": args.photo})
    meta = maps.read_meta(args.scan)
    with drawing(out):
        _draw(args, out, meta)
    said(out, f"Wrote {out}")
    return 0


def _check_show_flags(args):
    """BadInput (one line) for flags of ``show`` that do not fit its --kind."""
    if args.kind == "profile":
        if (args.x is None) == (args.y is None):
            raise BadInput("--kind profile needs exactly one of --x X (the line X = X mm, along Y) or --y Y (the line "
                           "Y = Y mm, along X)" + (", not both" if args.x is not None else ""))
        v = args.x if args.x is not None else args.y
        if not math.isfinite(v):
            raise BadInput(f"--{'x' if args.x is not None else 'y'} must be a finite number of mm, got {v:g}")
    elif args.x is not None or args.y is not None:
        raise BadInput(f"--{'x' if args.x is not None else 'y'} places the line of --kind profile; --kind {args.kind} "
                       "draws no line (add --kind profile)")
    if args.points and args.kind not in POINTS_KINDS:
        why = ("draws every probe already" if args.kind == "path" else
               "is a 3-D surface, which would hide them" if args.kind == "surface" else "draws contours on a photo")
        raise BadInput(f"--points marks the probes on --kind {', '.join(POINTS_KINDS)}; --kind {args.kind} {why}")
    if args.absolute and args.kind != "height":
        raise BadInput(f"--absolute is for --kind height (the stage Z itself), not --kind {args.kind}")


def _probe_points(s):
    """(x, y, usable) of the measured probes, for ``plots``' ``points``."""
    x, y = s.places
    d = s.done
    return x[d], y[d], s.usable[d]


def _outline(m, x, y, *, layer: bool = False):
    """The polygon a scattered map ``m`` is masked to, from the points it was built of
    (x, y mm): its smooth edge (``maps.views.probed_outline``); None for a lattice map,
    whose blank pixels are the lattice nodes not measured. ``layer``: the outline of a
    layer of ``m`` (the modulus), built of its own points with the default margin, half
    their spacing (``palpation.analysis.mechanics_layer``)."""
    from maps import views
    from maps.scattered import nearest_spacing
    margin = m.metadata.get("margin_mm")
    if not views.is_scattered(m) or margin is None or len(x) < 4:
        return None
    if layer:
        margin = 0.5 * nearest_spacing(np.column_stack([x, y]))
    return views.probed_outline(x, y, float(margin)) if np.isfinite(margin) else None


def _draw_height(args, out, name, imported, cfg, s):
    """``show --kind height``: the surface height map less its least-squares plane, um,
    + towards the probe (or, --absolute, the stored height itself)."""
    import maps
    from maps import plots

    h = maps.load_surface(args.scan)
    if h is None:
        why = ("the scan used [probe] surface = \"fixed\"" if cfg.probe.surface == "fixed" else
               "too few points met the surface for one, or the file has not been mapped yet (palpation map)")
        raise BadInput(f"{args.scan}: has no surface height map (/entry/surface): {why}")
    x, y = s.places
    # the points the height map was built of (palpation.run: an import's measured points,
    # a scan's usable ones), each with a height
    ok = (s.done if imported else s.usable) & np.isfinite(s.surface_z)
    points = _probe_points(s) if args.points else None
    outline = _outline(h, x[ok], y[ok])
    if args.absolute:
        label = "height above the fitted plane (mm)" if imported else "stage Z of the surface (mm)"
        plots.plot_height(h, out, title=f"{name}: surface height", label=label, points=points, outline=outline)
        return
    from ..stored import height_view
    try:
        H, label, caption = height_view(h, x[ok], y[ok], s.surface_z[ok], imported=imported)
    except ValueError as exc:
        raise BadInput(f"{args.scan}: no plane to take out of the height ({exc}); draw it with --absolute") from None
    plots.plot_height(H, out, title=f"{name}: surface height less its plane", label=label, unit="um", points=points,
                      outline=outline, caption=caption)


def _draw_profile(args, out, name, m, view, signal, s, found, truth):
    """``show --kind profile``: the map along the line --x or --y, its +-2 std band where
    the map's standard deviation is known."""
    from maps import plots, views
    quantity = "modulus" if signal == "modulus" else "stiffness"
    note = ""
    try:
        view.metadata["std"] = views.map_std(m, s, quantity)[0]
    except ValueError as exc:
        view.metadata.pop("std", None)
        note = f"; no error band: {exc}"
    flag = f"--{'x' if args.x is not None else 'y'} {args.x if args.x is not None else args.y:g}"
    try:
        line = views.section(view, x=args.x, y=args.y)
    except ValueError as exc:
        raise BadInput(f"{flag}: {exc}; give a line through the map") from None
    if np.isfinite(line.stiffness).sum() < 2:   # a line across a one-row map, or through unmeasured pixels only
        raise BadInput(f"{flag}: the map has {'no value' if not np.isfinite(line.stiffness).any() else 'one value'} "
                       f"along that line ({line.stiffness.size} pixels); give a line along the map's measured part"
                       + (" (a one-row map: the profile along its row is --kind profile with --y of that row)"
                          if min(m.stiffness.shape) == 1 else ""))
    along_x = args.y is not None
    at = float(line.y[0] if along_x else line.x[0])
    c = 1 if along_x else 0   # the inclusions the line crosses
    crossed = [i for i in (found or []) if abs(i.center_mm[c] - at) < i.diameter_mm / 2]
    shown = [t for t in (truth or []) if abs(t["center_mm"][c] - at) < t["diameter_mm"] / 2]
    near = None
    if args.points:
        x, y = s.places
        v = s.modulus if quantity == "modulus" else s.stiffness
        ok = s.usable & np.isfinite(v)
        half = 0.5 * float(m.metadata.get("lattice_step_mm") or m.metadata.get("point_spacing_mm") or m.spacing_mm)
        across, along = (y, x) if along_x else (x, y)
        sel = ok & (np.abs(across - at) <= half + 1e-9)
        near = (along[sel], v[sel])
    axes = plots.SURFACE_AXES if m.metadata.get("coordinates") == "surface" else ("stage X (mm)", "stage Y (mm)")
    where = f"{axes[1 if along_x else 0].split(' (')[0]} = {at:g} mm{note}"
    what = "Hertz modulus" if quantity == "modulus" else "stiffness"
    plots.plot_profile(line, out, inclusions=crossed, truth=shown, samples=near, where=where,
                       title=f"{name}: {what} profile")


def _draw(args, out, meta):
    from pathlib import Path

    import maps
    from maps import plots

    from ..analysis import is_imported
    name = Path(args.scan).name
    imported = is_imported(meta)
    cfg = file_config(args.scan, strict=False)
    region = None if imported else (*cfg.scan.x_mm, *cfg.scan.y_mm)
    if args.signal and args.kind in ("path", "height"):
        raise BadInput(f"--signal {args.signal} chooses the map drawn by --kind surface, heatmap, std, profile or "
                       f"overlay; --kind {args.kind} draws no map of it")
    need = args.points or args.kind in ("std", "profile", "height", "path")
    s = maps.read_samples(args.scan) if need else None
    if args.kind == "path":
        adaptive = not imported and cfg.scan.strategy == "adaptive"
        done = np.nonzero(s.done)[0]
        order = done[np.argsort(s.time[done], kind="stable")] if adaptive else None
        plots.plot_path(s.x, s.y, s.done, s.stiffness, out, title=f"{name}: "
                        + ("probed points, in record order" if imported else
                           "adaptive scan, in probing order" if adaptive else "scan path"),
                        names=plots.SURFACE_AXES if imported else None, order=order,
                        **({} if imported else plan_boxes(cfg, meta)))
    elif args.kind == "height":
        _draw_height(args, out, name, imported, cfg, s)
    else:
        m = maps.load(args.scan)
        # the map drawn: --signal, else what the stored detections were found in, else [detect] signal
        signal = args.signal or m.metadata.get("detection_signal") or cfg.detect.signal
        view = m
        if signal == "modulus":
            try:
                view = maps.layer_map(m, "modulus")
            except ValueError as exc:
                raise BadInput(f"{args.scan}: {exc}; draw the stiffness (--signal stiffness)") from None
        what = "Hertz modulus" if signal == "modulus" else "stiffness"
        if args.kind == "surface":
            plots.plot_surface(view, out, title=f"{name}: {what} surface")
            return
        from maps import views
        if s is None and views.is_scattered(m):   # its smooth edge is the points'
            s = maps.read_samples(args.scan)
        points = _probe_points(s) if args.points else None
        outline = None
        if s is not None:   # a scattered map's smooth edge: the points it was built of
            x, y = s.places
            layer = signal == "modulus"
            ok = s.usable & np.isfinite(s.modulus if layer else s.stiffness)
            outline = _outline(m, x[ok], y[ok], layer=layer)
        from ..analysis import file_detections
        found = file_detections(args.scan, m, signal=signal).found   # stored, else as the engine finds them
        if found is None and not plots.is_line(m):
            found = []   # too small a field to detect in: the map alone
        truth = meta["sim"]["inclusions"] if meta["sim"] else None
        if args.kind == "std":
            try:
                sm = views.std_map(m, s, "modulus" if signal == "modulus" else "stiffness")
            except ValueError as exc:
                raise BadInput(f"{args.scan}: --kind std: {exc}") from None
            plots.plot_std(sm, out, inclusions=found, points=points, outline=outline,
                           title=f"{name}: {what} standard deviation")
            return
        if args.kind == "profile":
            _draw_profile(args, out, name, m, view, signal, s, found, truth)
            return
        if args.kind == "overlay":
            x0, x1, y0, y1 = args.photo_extent_mm
            e = plots._extent(m)
            if x1 <= e[0] or x0 >= e[1] or y1 <= e[2] or y0 >= e[3]:
                raise BadInput(f"--photo-extent-mm {x0:g},{x1:g},{y0:g},{y1:g}: the photo does not overlap the map "
                               f"(X {e[0]:g} to {e[1]:g}, Y {e[2]:g} to {e[3]:g} mm); give the stage X, Y of the "
                               "photo's edges")
            plots.plot_overlay(view, args.photo_image, args.photo_extent_mm, out, inclusions=found,
                               title=f"{name}: {what} contours on the sample")
            return
        on = m.metadata.get("detection_signal", signal) if m.inclusions is not None else signal
        plots.plot_heatmap(view, out, inclusions=found, truth=truth, region=region, points=points, outline=outline,
                           title=f"{name}: {what} and detections" + (f" (found on the {on})" if on != signal else ""))


@scan_errors
def cmd_report(args):
    from pathlib import Path

    from ..report import write_report

    from maps import outputs

    if args.output is not None and not args.output.strip():
        raise BadInput("-o/--output is empty: give the report's name, such as report.pdf (or - for standard output)")
    out = Path(args.output) if args.output else Path(args.scan).with_name(Path(args.scan).stem + "_report.pdf")
    try:
        stream = outputs.kind(out) != "file"
    except outputs.OutputError as exc:
        raise BadInput(str(exc)) from None
    if not stream and out.suffix.lower() != ".pdf":
        raise BadInput(f"{out}: a report is a PDF; give -o a name ending in .pdf (or - for standard output)")
    checked_picture(out, ".pdf")
    not_an_input(out, {"the scan file": args.scan})
    with drawing(out):
        write_report(args.scan, out)
    said(out, f"Wrote {out}")
    return 0


@scan_errors
def cmd_info(args):
    """``info SCAN.h5 ...``: each file in turn (``_info_one``); ``--summary``: a row per file."""
    return _each_file(args, _info_one)


@scan_errors
def _info_one(args):
    """Print the summary of the one scan file ``args.scan``; its row of a batch summary."""
    import maps
    from maps import scanfile

    meta = maps.read_meta(args.scan)
    s = maps.read_samples(args.scan)
    status = scanfile.describe_status(args.scan, meta)
    print(f"{args.scan}")
    print(f"  status:     {status}")
    from ..stored import sample_line
    sample = sample_line(args.scan)
    if sample:
        print(f"  sample:     {sample}")
    print(f"  program:    {meta['program_name']} {meta['version']}")
    print(f"  started:    {meta['start_time']}   ended: {meta['end_time'] or '-'}")
    done = s.done
    if s.sliding:
        print(f"  ramps:      {int(done.sum())} of {len(done)} slid, {int(s.usable.sum())} usable (one estimate each)")
        try:
            recs = scanfile.read_sliding_records(args.scan)
            if recs is not None:
                print(f"  records:    {len(recs['t_s'])} readings, as imported")
            else:
                print(f"  stream:     {len(scanfile.read_stream(args.scan))} readings")
        except scanfile.ScanFileError as exc:
            print(f"  stream:     unreadable ({exc})")
    else:
        print(f"  points:     {int(done.sum())} of {len(done)} measured, {int(s.usable.sum())} usable")
    from ..analysis import is_imported
    own = None if is_imported(meta) else file_config(args.scan, strict=False)
    if own is not None and own.scan.strategy == "adaptive":
        own_budget = own.scan.budget
        print(f"  strategy:   adaptive: the {int((~done).sum())} lattice points not measured "
              + (("were not needed (every one classified" + (", or the budget reached)" if own_budget else ")"))
                 if meta["status"] == scanfile.Status.COMPLETE
                 else "are unprobed so far"))
    for bit, name in scanfile.FLAG_NAMES.items():
        if bit != scanfile.MEASURED and (s.flags & bit).any():
            print(f"              {int(((s.flags & bit) != 0).sum())} flagged {name}")
    if done.any():
        k = s.stiffness[s.usable]
        if len(k):
            print(f"  stiffness:  {np.nanmin(k):.3f} .. {np.nanmax(k):.3f} N/mm (median {np.nanmedian(k):.3f})")
        e = s.modulus[s.usable & np.isfinite(s.modulus)]
        if len(e):
            print(f"  modulus:    {np.min(e):.4g} .. {np.max(e):.4g} kPa (median {np.median(e):.4g}; Hertz fits, "
                  f"{len(e)} of {int(s.usable.sum())} usable ramps)")
        holds = relaxation_summary(s)
        if holds:
            print(f"  relaxation: {holds}")
        x, y = s.places
        if s.sliding:   # its ramps where they were taken (a raster's region: its planned points)
            x, y = x[done], y[done]
        x, y = x[np.isfinite(x)], y[np.isfinite(y)]
        if len(x):
            print(f"  region:     X {x.min():g}..{x.max():g} mm, Y {y.min():g}..{y.max():g} mm")
    z = s.surface_z[s.usable & np.isfinite(s.surface_z)]
    if len(z) and is_imported(meta) and s.sliding:
        print(f"  surface:    {z.min():.3f} .. {z.max():.3f} mm above the plane fitted to the probe's path "
              "(each ramp's contact point)")
    elif len(z) and is_imported(meta):
        print(f"  surface:    {z.min():.3f} .. {z.max():.3f} mm above the plane fitted to it "
              f"(up to {s.depths.shape[1]} force-depth points a sample)")
    elif len(z) and s.sliding:
        print(f"  surface:    stage Z {z.min():.3f} .. {z.max():.3f} mm where each ramp's contact-point fit put it")
    elif len(z):
        print(f"  surface:    stage Z {z.min():.3f} .. {z.max():.3f} mm where the probe met it "
              f"({s.depths.shape[1]} force-depth points a sample)")
    if meta["has_map"]:
        m = maps.load(args.scan)
        layers = [k for k in scanfile.MAP_LAYERS if isinstance(m.metadata.get(k), np.ndarray)]
        print(f"  map:        {m.stiffness.shape[1]} x {m.stiffness.shape[0]} at {m.spacing_mm:g} mm"
              + (f" (stiffness; also {', '.join(layers)})" if layers else ""))
        for i, line in enumerate(m.metadata.get("fallbacks") or []):   # what the map's build fell back on
            print(f"  {'map fallbacks:' if i == 0 else '':14} {line}")
        print(f"  inclusions: {len(m.inclusions or [])}" + (" (found on the modulus map)"
                                                          if m.metadata.get("detection_signal") == "modulus" else ""))
        if not m.inclusions and m.metadata.get("no_detection"):   # why the detector could not run
            print(f"              no detection: {m.metadata['no_detection']}")
        try:
            runs = scanfile.detection_runs(args.scan)
        except scanfile.ScanFileError as exc:   # an earlier run damaged: the rest of the file still reads
            print(f"              the detection runs cannot be read ({str(exc).split(': ', 1)[-1]})")
            runs = []
        shown = runs if len(runs) > 1 or any(r["stored_by"] for r in runs) else []
        if len(shown) > INFO_RUNS:
            print(f"              ({len(shown) - INFO_RUNS} earlier runs not listed; "
                  "maps.scanfile.detection_runs reads them all)")
            shown = shown[-INFO_RUNS:]
        for r in shown:
            pr = r["parameters"] or {}
            how = ", ".join(f"{k} {pr[k]:g}" for k in ("threshold_sigma", "min_diameter_mm") if k in pr)
            print(f"              {'current' if r['current'] else r['name'].rsplit('/', 1)[-1]}: "
                  f"{len(r['inclusions'])} on the {r['signal']}" + (f" ({how})" if how else "")
                  + (f", stored {r['stored_at']} by {r['stored_by']}" if r["stored_by"] else ""))
    else:
        print("  map:        none (palpation map builds it)")
    if meta["sim"]:
        incs = meta["sim"]["inclusions"]
        print(f"  simulation: phantom {meta['sim']['size_mm']} mm, {len(incs)} true inclusion(s)")
    from maps.scanfile import read_source
    src = read_source(args.scan)
    if src:
        print(f"  source:     imported from {src['name']} ({src['rows']} rows, {src['points']} points; "
              f"sha256 {src['sha256'][:16]}...)")
        print(f"              normal force = {src['normal_force']}, {src['sign_chosen']}; force noise "
              f"{src['force_noise_n']:.4g} N")
        print(f"              x, y: in the plane fitted to the surface (tilted {src['tilt_deg']:.1f} deg from the "
              f"data's z); surface_z: the height above it")
    return _summary_row(args.scan)


@scan_errors
def cmd_export(args):
    """``export SCAN.h5 ...``: the flags checked once, then each file in turn
    (``_export_one``); with several files the output's name holds ``{stem}``."""
    if (args.output is None) == (args.csv is None):
        raise BadInput("export takes one of -o OUT.csv (the force-depth records) or --csv OUT.csv (one row per "
                       "point)" + (", not both" if args.output is not None else ""))
    flag, out = ("-o/--output", args.output) if args.output is not None else ("--csv", args.csv)
    if not out.strip():
        raise BadInput(f"{flag} is empty: give the CSV's name")
    stems = {}
    for p in args.scan:
        stems.setdefault(stem(p), []).append(p)
    if len(args.scan) > 1:
        if STEM not in out:
            raise BadInput(f"{flag} {out}: with {len(args.scan)} scan files, give a name with {STEM} in it, such as "
                           f"'{STEM}_points.csv' ({STEM}: each scan file's name without .h5), so that each gets a CSV "
                           "of its own")
        same = next((ps for ps in stems.values() if len(ps) > 1), None)
        if same:
            raise BadInput(f"{same[0]} and {same[1]} have one stem, {stem(same[0])!r}: {flag} {out} would write both "
                           "to one CSV; put the directory in the name too, or export them apart")
    return _each_file(args, _export_one, ["rows", "csv"],
                      outputs=[out.replace(STEM, stem(p)) for p in args.scan])


@scan_errors
def _export_one(args):
    """Export the one scan file ``args.scan`` (``{stem}`` in the output's name: its
    stem); its row of a batch summary."""
    from ..importing import export_probing, export_samples

    out = (args.csv if args.csv is not None else args.output).replace(STEM, stem(args.scan))
    if args.csv is not None:
        n = export_samples(args.scan, out, force=args.force)
        said(out, f"Wrote {n} rows, one per probed point, to {out}")
    else:
        n, sliding = export_probing(args.scan, out, force=args.force)
        said(out, f"Wrote {n} rows of the sliding stream (t_s, x_mm, y_mm, z_mm, fx_n, fy_n, fz_n, nx, ny, nz) to {out}"
              if sliding else f"Wrote {n} rows of force-depth records to {out}")
    return dict(_summary_row(args.scan), rows=n, csv=out)
