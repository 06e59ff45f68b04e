"""``palpation report``: one page for a lab notebook. The run (file, status, times,
program), the configuration that matters (robot, probing, plan, devices, map and
detection settings), the plan, the stiffness map with its detections, the surface
(Fig. 15), the detections table and, for a simulated run, the score against the truth.

The page is one :class:`matplotlib.figure.Figure` (A4 portrait); text and table are
vector, the three pictures are the tool's own figures rendered in (at ``dpi``)."""
from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np

#: A4 portrait, inches
PAGE_IN = (8.27, 11.69)


def _raster(fig, dpi: int) -> np.ndarray:
    """``fig`` drawn to an RGBA array (one of the report's pictures)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    fig.set_dpi(dpi)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())


def _picture(ax, fig, dpi, caption):
    ax.imshow(_raster(fig, dpi), interpolation="antialiased")
    ax.set_axis_off()
    ax.set_title(caption, fontsize=8, loc="left", pad=2)


def _fmt(v, fmt):
    return "-" if v is None or not np.isfinite(v) else fmt.format(v)


def detection_rows(found) -> list[list[str]]:
    """The detections table: #, x, y (mm), diameter, depth (mm, with standard errors),
    peak (N/mm), contrast, SNR, one row per inclusion in the order detected; and the
    peak modulus (kPa) when they were found on the modulus (``detection_columns``)."""
    rows = []
    modulus = _on_modulus(found)
    for k, i in enumerate(found or []):
        rows.append([f"{k + 1}", f"{i.center_mm[0]:.2f}", f"{i.center_mm[1]:.2f}",
                     _fmt(i.diameter_mm, "{:.2f}") + ("" if not np.isfinite(i.diameter_std_mm)
                                                       else f" ± {i.diameter_std_mm:.2f}"),
                     _fmt(i.depth_mm, "{:.2f}") + ("" if not np.isfinite(i.depth_std_mm)
                                                   else f" ± {i.depth_std_mm:.2f}"),
                     f"{i.peak_n_per_mm:.3f}", f"{i.contrast:.2f}", _fmt(i.snr, "{:.1f}")]
                    + ([_fmt(i.peak_kpa, "{:.4g}")] if modulus else []))
    return rows


def _on_modulus(found) -> bool:
    return any(np.isfinite(getattr(i, "peak_kpa", np.nan)) for i in found or [])


def detection_columns(found) -> list[str]:
    """The table's column labels for ``found``."""
    return DETECTION_COLUMNS + (["peak (kPa)"] if _on_modulus(found) else [])


DETECTION_COLUMNS = ["#", "x (mm)", "y (mm)", "diameter (mm)", "depth (mm)", "peak (N/mm)", "contrast", "SNR"]


def summary_lines(path, meta, cfg, samples, signal: str | None = None) -> list[str]:
    """The run and its configuration, one fact per line; ``signal``: what the detections
    shown were found in (default ``[detect] signal``)."""
    from maps import scanfile

    from .stored import relaxation_summary
    done = samples.done
    lines = [f"File: {Path(path).name}    status: {scanfile.describe_status(path, meta)}",
             f"Program: {meta['program_name']} {meta['version']}    started {meta['start_time']}    "
             f"ended {meta['end_time'] or '-'}",
             f"Points: {int(done.sum())} of {len(done)} measured, {int(samples.usable.sum())} usable"]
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
        f"Map: spacing {cfg.map.spacing_mm:g} mm; detection on the {signal or cfg.detect.signal}: threshold "
        f"{cfg.detect.threshold_sigma:g} sigma, min diameter {cfg.detect.min_diameter_mm:g} mm",
    ]
    u = samples.usable
    e = samples.modulus[u & np.isfinite(samples.modulus)]
    if len(e):
        lines.append(f"Mechanics: Hertz modulus median {np.median(e):.4g} kPa ({len(e)} of {int(u.sum())} ramps; tip "
                     f"radius {p.tip_radius_mm:g} mm, Poisson {p.poisson_ratio:g})")
    holds = relaxation_summary(samples)
    if holds:
        lines.append(f"Relaxation (holds of {p.hold_s:g} s): {holds}")
    return lines


def build_report(path, *, dpi: int = 200):
    """The one-page report of scan file ``path`` as a Figure (A4 portrait)."""
    from matplotlib.figure import Figure

    import maps
    from maps import plots

    from .stored import file_config, plan_boxes
    from .run import is_imported

    meta = maps.read_meta(path)
    samples = maps.read_samples(path)
    imported = is_imported(meta)
    cfg = None if imported else file_config(path, strict=False)
    name = Path(path).name
    m = found = None
    no_map = ""
    try:
        m = maps.load(path)
    except maps.ScanFileError as exc:   # no map can be made: the page says why
        no_map = str(exc).split(": ", 1)[-1]
    why_not = "no map" if m is None else ""
    if m is not None:
        found = m.inclusions
        if found is None and plots.is_line(m):
            why_not = "a one-line map (the detector needs a 2-D field)"
        elif found is None:
            try:
                found = maps.detect_inclusions(m, (cfg.detect_params() if cfg else None),
                                               signal=cfg.detect.signal if cfg else "stiffness")
            except ValueError as exc:   # a field too small to detect in: not run, so not scored
                why_not = str(exc)
    truth = meta["sim"]["inclusions"] if meta["sim"] else None
    region = None if cfg is None else (*cfg.scan.x_mm, *cfg.scan.y_mm)

    page = Figure(figsize=PAGE_IN, layout="constrained")
    page.suptitle(f"Stiffness map report: {name}", fontsize=13, fontweight="bold")
    g = page.add_gridspec(6, 1, height_ratios=[0.8, 1.1, 1.1, 1.6, 0.8, 0.15])
    head = page.add_subplot(g[0])
    head.set_axis_off()
    # the map the detections were found in (the stored ones say; else [detect] signal)
    signal = (m.metadata.get("detection_signal") if m is not None and m.inclusions is not None else None) \
        or (cfg.detect.signal if cfg else "stiffness")
    lines = [w for line in summary_lines(path, meta, cfg, samples, signal) for w in textwrap.wrap(line, 110)]
    head.text(0, 1, "\n".join(lines), va="top", ha="left", fontsize=7.5, family="monospace",
              transform=head.transAxes)

    plan_ax = page.add_subplot(g[1])
    boxes = {} if cfg is None else plan_boxes(cfg, meta)
    _picture(plan_ax, plots.plot_path(samples.x, samples.y, samples.done, samples.stiffness, title="Plan",
                                      names=plots.SURFACE_AXES if imported else None, **boxes),
             dpi, "Plan: the points in visiting order, start and end, sample and soft limits")
    map_ax = page.add_subplot(g[2])
    surf_ax = page.add_subplot(g[3])
    if m is not None:
        view, what = m, "stiffness (N/mm)"
        if signal == "modulus" and isinstance(m.metadata.get("modulus"), np.ndarray):
            view, what = maps.layer_map(m, "modulus"), "Hertz modulus (kPa)"
        _picture(map_ax, plots.plot_heatmap(view, inclusions=found or [], truth=truth, region=region,
                                            title=what.split(" (")[0].capitalize() + " and detections"),
                 dpi, f"Map: {what}, detections numbered as in the table")
        _picture(surf_ax, plots.plot_surface(m, title="Stiffness surface"), dpi,
                 "Surface (Fig. 15): contours from 3 sigma above the tissue")
    else:
        for ax in (map_ax, surf_ax):
            ax.set_axis_off()
            ax.text(0.5, 0.5, "\n".join(textwrap.wrap(f"no map: {no_map}", 80)), ha="center", va="center",
                    transform=ax.transAxes, fontsize=8)

    tab = page.add_subplot(g[4])
    tab.set_axis_off()
    rows = detection_rows(found)
    if rows:
        t = tab.table(cellText=rows, colLabels=detection_columns(found), loc="upper center", cellLoc="center")
        t.auto_set_font_size(False)
        t.set_fontsize(7.5)
        t.scale(1.0, 1.2)
        tab.set_title(f"{len(rows)} inclusion(s) detected", fontsize=9, loc="left")
    else:
        tab.text(0.0, 0.9, "No inclusions detected." if found is not None else
                 "\n".join(textwrap.wrap(f"No detection: {why_not}.", 110)), fontsize=9, transform=tab.transAxes,
                 va="top")
    foot = page.add_subplot(g[5])
    foot.set_axis_off()
    note = ""
    if truth is not None and found is not None:
        from .stored import scanned_region
        sc = maps.score(found, truth, region=scanned_region(path))   # as detect scores it: the scanned area
        fmt = lambda v, f: "n/a" if v is None else f.format(v)  # noqa: E731
        note = (f"Against the simulation truth: recall {fmt(sc['recall'], '{:.2f}')}, precision "
                f"{fmt(sc['precision'], '{:.2f}')}, mean centre error {fmt(sc['mean_center_error_mm'], '{:.2f} mm')}, "
                f"mean diameter error {fmt(sc['mean_diameter_error_mm'], '{:+.2f} mm')}")
    foot.text(0, 1, note, fontsize=8, va="top", transform=foot.transAxes)
    return page


def write_report(path, out, *, dpi: int = 200) -> Path:
    """Write the report of scan file ``path`` to the PDF ``out`` (atomically); its
    metadata name the scan file."""
    from maps.plots import save_figure
    page = build_report(path, dpi=dpi)
    save_figure(page, out, ".pdf", metadata={"Title": f"Stiffness map report: {Path(path).name}",
                                     "Subject": str(Path(path).resolve()), "Creator": "palpation report"})
    return Path(out)
