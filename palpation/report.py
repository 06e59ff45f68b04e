"""``palpation report``: a PDF for a lab notebook, A4 portrait, vector throughout (its
only images are the maps' own pixels and their colour bars' strips).

Page 1: the run (file, status, times, program), the configuration that matters (robot,
probing, plan, devices, map and detection settings), the map with its detections, the
detections table (position, diameter and depth each with its standard error, peak,
contrast, SNR) and, for a simulated run, the score against the truth. A table longer
than the page goes on over further pages. Then the plan as planned beside the path as
taken, and the stiffness surface (Fig. 15) with the surface height map and the modulus
map when the file has them.

No text is set smaller than ``MIN_FONT_PT``."""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

#: A4 portrait, inches
PAGE_IN = (8.27, 11.69)
#: the smallest type on any page, pt: readable when the page is printed or pasted whole
MIN_FONT_PT = 7.0
#: the report's body type, pt
BODY_PT = 8.0
#: detection rows on the first page, and on each page that continues the table
FIRST_PAGE_ROWS = 12
MORE_PAGE_ROWS = 45
#: characters per line of the run's summary (monospace at BODY_PT across the page)
SUMMARY_WIDTH = 105


def _fmt(v, fmt):
    return "-" if v is None or not np.isfinite(v) else fmt.format(v)


def _pm(v, std, fmt="{:.2f}") -> str:
    """``v ± std`` (the standard error), or ``v`` alone when it has none."""
    return _fmt(v, fmt) + ("" if std is None or not np.isfinite(std) else " ± " + fmt.format(std))


def detection_rows(found) -> list[list[str]]:
    """The detections table: #, x, y, diameter, depth (mm, each ± its standard error),
    peak (N/mm), contrast, SNR, one row per inclusion in the order detected; and the
    peak modulus (kPa) when they were found on the modulus (``detection_columns``)."""
    rows = []
    modulus = _on_modulus(found)
    for k, i in enumerate(found or []):
        rows.append([f"{k + 1}", _pm(i.center_mm[0], getattr(i, "x_std_mm", np.nan)),
                     _pm(i.center_mm[1], getattr(i, "y_std_mm", np.nan)),
                     _pm(i.diameter_mm, i.diameter_std_mm), _pm(i.depth_mm, i.depth_std_mm),
                     f"{i.peak_n_per_mm:.3f}", f"{i.contrast:.2f}", _fmt(i.snr, "{:.1f}")]
                    + ([_fmt(i.peak_kpa, "{:.4g}")] if modulus else []))
    return rows


def _on_modulus(found) -> bool:
    return any(np.isfinite(getattr(i, "peak_kpa", np.nan)) for i in found or [])


def detection_columns(found) -> list[str]:
    """The table's column labels for ``found``."""
    return DETECTION_COLUMNS + (["peak (kPa)"] if _on_modulus(found) else [])


DETECTION_COLUMNS = ["#", "x (mm)", "y (mm)", "diameter (mm)", "depth (mm)", "peak (N/mm)", "contrast", "SNR"]


def summary_lines(path, meta, cfg, samples, signal: str | None = None, stored: dict | None = None) -> list[str]:
    """The run and its configuration, one fact per line; ``signal``: what the detections
    shown were found in (default ``[detect] signal``); ``stored``: the current stored
    detection run (``maps.scanfile.detection_runs``), whose parameters are then the
    ones named (those that found the table), with when and by what they were stored."""
    from maps import scanfile

    from .stored import relaxation_summary
    done = samples.done
    lines = [f"File: {Path(path).name}    status: {scanfile.describe_status(path, meta)}",
             f"Program: {meta['program_name']} {meta['version']}    started {meta['start_time']}    "
             f"ended {meta['end_time'] or '-'}",
             f"Points: {int(done.sum())} of {len(done)} measured, {int(samples.usable.sum())} usable"]
    from .stored import sample_line
    sample = sample_line(path)
    if sample:
        lines.insert(1, f"Sample: {sample}")
    if cfg is None:
        lines.append("Imported probing records (no scan configuration)")
        return lines
    r, p, sc = cfg.robot, cfg.probe, cfg.scan
    lines += [
        f"Robot: L = {r.length_mm:g} mm, pitch radius {r.pitch_radius_mm:g} mm, E = {r.youngs_modulus_mpa:g} MPa, "
        f"tube {r.tube_outer_mm:g}/{r.tube_inner_mm:g} mm, kappa {r.kappa:g}, theta_c {r.theta_c_deg:g} deg",
        f"Probe: theta_L = {p.theta_l_deg:g} deg, delta = {p.delta_deg:g} deg, depth {p.depth_mm:g} mm, "
        f"surface {p.surface}, {p.depth_steps} depth steps, force limit {p.max_force_n:g} N",
        f"Plan: {sc.strategy}, X {sc.x_mm[0]:g} to {sc.x_mm[1]:g} mm, Y {sc.y_mm[0]:g} to {sc.y_mm[1]:g} mm, "
        f"step {sc.step_mm:g} mm, {sc.order}",
        f"Devices: stage {cfg.stage.driver}" + (f" on {cfg.stage.port}" if cfg.stage.driver != "sim" else "")
        + f", load cells {cfg.loadcells.driver}" + (f" on {cfg.loadcells.port}" if cfg.loadcells.driver != "sim" else ""),
    ]
    pr = (stored or {}).get("parameters") or {}
    thr = pr.get("threshold_sigma", cfg.detect.threshold_sigma)
    dmin = pr.get("min_diameter_mm", cfg.detect.min_diameter_mm)
    how = (f" (stored {stored['stored_at']} by {stored['stored_by']})" if stored and stored.get("stored_by") else
           " (the config's [detect])" if not stored else "")
    lines.append(f"Map: spacing {cfg.map.spacing_mm:g} mm; detection on the {signal or cfg.detect.signal}: threshold "
                 f"{thr:g} sigma, min diameter {dmin:g} mm{how}")
    u = samples.usable
    e = samples.modulus[u & np.isfinite(samples.modulus)]
    if len(e):
        lines.append(f"Mechanics: Hertz modulus median {np.median(e):.4g} kPa ({len(e)} of {int(u.sum())} ramps; tip "
                     f"radius {p.tip_radius_mm:g} mm, Poisson {p.poisson_ratio:g})")
    holds = relaxation_summary(samples)
    if holds:
        lines.append(f"Relaxation (holds of {p.hold_s:g} s): {holds}")
    return lines


def _plan_height(x_span: float, y_span: float, *, extra: float = 1.5) -> float:
    """Inches a to-scale plan view of ``x_span`` x ``y_span`` mm takes across the page:
    the drawing (about 6.3 in wide) plus ``extra`` for its title, labels and legend."""
    return float(np.clip(6.3 * y_span / max(x_span, 1e-9), 0.6, 6.5) + extra)


def _stack(page, heights):
    """Subfigures of ``page`` stacked top down, ``heights`` inches each, the rest of the
    page left blank at the bottom (a page is filled from its top, not stretched)."""
    free = PAGE_IN[1] - 0.6 - sum(heights)   # 0.6 in: the page title
    ratios = list(heights) + ([free] if free > 0.05 else [])
    figs = list(np.atleast_1d(page.subfigures(len(ratios), 1, height_ratios=ratios)))
    return figs[:len(heights)]


def _page(title: str):
    from matplotlib.figure import Figure
    page = Figure(figsize=PAGE_IN, layout="constrained")
    page.suptitle(title, fontsize=12, fontweight="bold")
    return page


def _text(fig, text: str, *, size: float = BODY_PT, **kw):
    fig.text(0.0, 1.0, text, va="top", ha="left", fontsize=size, transform=fig.transSubfigure, **kw)


def _table(fig, rows, columns, title: str):
    """The detections ``rows`` as a table filling ``fig`` from its top."""
    ax = fig.add_subplot()
    ax.set_axis_off()
    ax.set_title(title, fontsize=9, loc="left")
    t = ax.table(cellText=rows, colLabels=columns, loc="upper center", cellLoc="center")
    t.auto_set_font_size(False)
    t.set_fontsize(BODY_PT)
    t.auto_set_column_width(list(range(len(columns))))
    t.scale(1.0, 1.25)
    return t


def _no_map(fig, why: str):
    fig.text(0.5, 0.5, "\n".join(textwrap.wrap(f"no map: {why}", 80)), ha="center", va="center", fontsize=BODY_PT,
             transform=fig.transSubfigure)


def _analysis(path, cfg, meta, m):
    """The detections a report shows (``analysis.file_detections``: the file's stored
    ones, else found as the engine finds them) and, when there are none, why."""
    if m is None:
        return None, "no map"
    from .analysis import file_detections
    d = file_detections(path, m)
    return d.found, d.reason or ""


def _planned(samples, cfg):
    """The plan as planned: the points (x, y) mm and the visiting order a plan drawing
    shows, and its caption. A file's rows are its plan's points in planned order; an
    adaptive plan fixes only its coarse pass in advance."""
    x, y = samples.x, samples.y
    if cfg is not None and cfg.scan.strategy == "adaptive":
        from .planning import make_plan
        try:
            coarse = np.asarray(make_plan(cfg)[0].coarse, int)
        except (ValueError, AttributeError):
            coarse = None
        if coarse is not None and len(coarse) and coarse.max() < len(x):
            most = f"at most {cfg.scan.budget} probes" if cfg.scan.budget else "until every point is classified"
            return x, y, coarse, f"as planned: a coarse pass, the rest chosen as the scan learns ({most})"
    return x, y, None, "as planned"


def _taken(samples):
    """The path as taken: the finished points in the order they were measured (a resumed
    or adaptive scan's own order), as indices into the rows."""
    done = np.nonzero(samples.done)[0]
    t = samples.time[done]
    return done[np.argsort(np.where(np.isfinite(t), t, np.inf), kind="stable")]


def build_report(path) -> list:
    """The report of scan file ``path``: its pages, each an A4 portrait
    :class:`matplotlib.figure.Figure` (see the module's docstring for what is on them)."""
    import maps
    from maps import plots

    from .analysis import is_imported
    from .stored import file_config, height_view, plan_boxes, scanned_region

    meta = maps.read_meta(path)
    samples = maps.read_samples(path)
    imported = is_imported(meta)
    cfg = None if imported else file_config(path, strict=False)
    name = Path(path).name
    m, no_map = None, ""
    try:
        m = maps.load(path)
    except maps.ScanFileError as exc:   # no map can be made: the page says why
        no_map = str(exc).split(": ", 1)[-1]
    found, why_not = _analysis(path, cfg, meta, m)
    truth = meta["sim"]["inclusions"] if meta["sim"] else None
    region = None if cfg is None else (*cfg.scan.x_mm, *cfg.scan.y_mm)
    # the map the detections were found in (the stored ones say; else [detect] signal)
    signal = (m.metadata.get("detection_signal") if m is not None and m.inclusions is not None else None) \
        or (cfg.detect.signal if cfg else "stiffness")
    title = f"Stiffness map report: {name}"
    pages = []

    # -- page 1: the run, the map, the detections ---------------------------------------
    rows = detection_rows(found)
    first = rows[:FIRST_PAGE_ROWS]
    page = _page(title)
    from maps import scanfile
    runs = scanfile.detection_runs(path) if m is not None and m.inclusions is not None else []
    current = runs[-1] if runs and runs[-1]["current"] else None
    lines = [w for line in summary_lines(path, meta, cfg, samples, signal, current)
             for w in textwrap.wrap(line, SUMMARY_WIDTH)]
    table_h = 0.5 + 0.24 * (len(first) + 1) if first else 0.6
    spans = (np.ptp(region[:2]), np.ptp(region[2:])) if region else \
        ((np.ptp(m.x), np.ptp(m.y)) if m is not None else (1.0, 0.5))
    head, picture, tab, foot = _stack(page, [0.15 + 0.135 * len(lines), _plan_height(*spans), table_h, 0.4])
    _text(head, "\n".join(lines), family="monospace")
    if m is not None:
        view, what = m, "stiffness (N/mm)"
        if signal == "modulus" and isinstance(m.metadata.get("modulus"), np.ndarray):
            view, what = maps.layer_map(m, "modulus"), "Hertz modulus (kPa)"
        plots.plot_heatmap(view, inclusions=found or [], truth=truth, region=region, figure=picture,
                           title=f"Map: {what.split(' (')[0]}, detections numbered as in the table")
    else:
        _no_map(picture, no_map)
    if first:
        more = f" (rows 1-{len(first)} here, the rest on the pages after)" if len(rows) > len(first) else ""
        _table(tab, first, detection_columns(found), f"{len(rows)} inclusion(s) detected on the {signal}{more}; "
                                                      "± one standard error of the fit")
    else:
        _text(tab, "No inclusions detected." if found is not None else
              "\n".join(textwrap.wrap(f"No detection: {why_not}.", SUMMARY_WIDTH)), size=9)
    if truth is not None and found is not None:
        sc = maps.score(found, truth, region=scanned_region(path))   # as detect scores it: the scanned area
        fmt = lambda v, f: "n/a" if v is None else f.format(v)  # noqa: E731
        _text(foot, f"Against the simulation truth: recall {fmt(sc['recall'], '{:.2f}')}, precision "
                    f"{fmt(sc['precision'], '{:.2f}')}, mean centre error {fmt(sc['mean_center_error_mm'], '{:.2f} mm')}, "
                    f"mean diameter error {fmt(sc['mean_diameter_error_mm'], '{:+.2f} mm')}")
    pages.append(page)
    for k in range(len(first), len(rows), MORE_PAGE_ROWS):   # the table goes on
        page = _page(f"{title}: detections, continued")
        chunk = rows[k:k + MORE_PAGE_ROWS]
        _table(page, chunk, detection_columns(found), f"inclusions {k + 1}-{k + len(chunk)} of {len(rows)}")
        pages.append(page)

    # -- page 2: the plan as planned, the path as taken ---------------------------------
    page = _page(f"{title}: plan and path")
    sx, sy = samples.places
    fin = np.isfinite(sx) & np.isfinite(sy)
    spans = (np.ptp(sx[fin]), np.ptp(sy[fin])) if fin.any() else (1.0, 0.5)
    h = min(_plan_height(*spans, extra=2.0), (PAGE_IN[1] - 0.7) / 2)
    planned_fig, taken_fig = _stack(page, [h, h])
    boxes = {} if cfg is None else plan_boxes(cfg, meta)
    names = plots.SURFACE_AXES if imported else None
    x, y, coarse, caption = _planned(samples, cfg)
    plots.plot_path(x, y, np.zeros(len(x), bool), samples.stiffness, names=names, order=coarse, figure=planned_fig,
                    title="Plan " + caption, **boxes)
    order = _taken(samples)
    plots.plot_path(sx, sy, samples.done, samples.stiffness, names=names, order=order, figure=taken_fig,
                    title="Path as taken, in the order measured", **boxes)
    pages.append(page)

    # -- page 3: the surface (Fig. 15), and the height and modulus maps -----------------
    if m is not None:
        extra = []
        height = maps.load_surface(path)
        if height is not None and not plots.is_line(height):
            extra.append("height")
        if isinstance(m.metadata.get("modulus"), np.ndarray) and signal != "modulus" and not plots.is_line(m):
            extra.append("modulus")
        page = _page(f"{title}: surfaces")
        figs = page.subfigures(1 + len(extra), 1, height_ratios=[1.4] + [1.0] * len(extra)) if extra else [page]
        figs = list(np.atleast_1d(figs))
        plots.plot_surface(m, figure=figs[0], zoom=0.95,   # (the page's width: the axes' labels inside it)
                           title="Stiffness surface (Fig. 15): contours from 3 sigma above the tissue")
        for fig, kind in zip(figs[1:], extra):
            if kind == "height":
                ok = (samples.done if imported else samples.usable) & np.isfinite(samples.surface_z)
                try:   # as show --kind height draws it: less its plane, in um
                    H, label, caption = height_view(height, sx[ok], sy[ok], samples.surface_z[ok], imported=imported)
                    plots.plot_height(H, figure=fig, title="Surface height less its plane", label=label, unit="um",
                                      caption=caption)
                except ValueError:   # no plane to take out: the height itself
                    plots.plot_height(height, figure=fig, title="Surface height", label="stage Z of the surface (mm)")
            else:
                plots.plot_heatmap(maps.layer_map(m, "modulus"), inclusions=[], region=region, figure=fig,
                                   title="Hertz modulus map")
        pages.append(page)
    return pages


def write_report(path, out) -> Path:
    """Write the report of scan file ``path`` to the PDF ``out`` (atomically); its
    metadata name the scan file."""
    from maps.plots import save_pages
    save_pages(build_report(path), out, metadata={"Title": f"Stiffness map report: {Path(path).name}",
                                                  "Subject": str(Path(path).resolve()), "Creator": "palpation report"})
    return Path(out)
