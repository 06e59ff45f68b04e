"""What a scan file says about the run that made it, for the commands that read it: the
config it was made with, the region its measured points cover, and the boxes a picture
of its plan draws around the path."""
from __future__ import annotations

from .errors import BadInput


def file_config(path, *, strict: bool = True):
    """The config the file was made with. One that does not load stops (BadInput naming
    why) when ``strict`` — a map or detection with the defaults' step and thresholds
    would be wrong without a word —, else is a warning and the defaults (for drawing)."""
    import warnings

    from maps import read_meta, read_samples
    from . import config
    meta = read_meta(path)
    try:
        cfg = config.parse(meta["config"], f"{path}:/entry/config") if meta["config"] else None
    except BadInput as exc:
        cfg, why = None, exc
    if cfg is not None:
        return cfg
    read_samples(path)   # a damaged file is reported as such before its config
    if not meta["config"]:
        if strict:
            raise BadInput(f"{path}: has no stored config (/entry/config is empty); it was not written by palpation "
                           "scan or import")
        warnings.warn(f"{path}: has no stored config; drawing with the defaults", stacklevel=2)
        return config.defaults()
    if strict:
        raise BadInput(f"{why} (the file's stored config; for detect, give one with --config)") from None
    warnings.warn(f"{why}; drawing with the defaults", stacklevel=2)
    return config.defaults()


def scanned_region(path):
    """(x0, x1, y0, y1) mm of the measured points, or None."""
    from maps import read_samples
    s = read_samples(path)
    if not s.done.any():
        return None
    x, y = s.x[s.done], s.y[s.done]
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def plan_boxes(cfg, meta=None) -> dict:
    """What a plan picture shows around the path: the planned region, the stage's soft
    limits and (simulated rig) the sample's outline, each (x0, x1, y0, y1) mm."""
    lim = cfg.stage.limits_mm
    boxes = {"region": (*cfg.scan.x_mm, *cfg.scan.y_mm), "limits": (*lim[0], *lim[1])}
    size = meta["sim"].get("size_mm") if meta and meta.get("sim") else None
    if size is None and cfg.stage.driver == "sim":
        size = cfg.sim_phantom.size_mm
    if size is not None:   # the simulated strip: its corner at stage X = Y = 0
        boxes["outline"] = (0.0, float(size[0]), 0.0, float(size[1]))
    return boxes


def relaxation_summary(samples) -> str | None:
    """One line on a file's holds (``maps.Samples``): how many relaxations were resolved
    of the usable points that held, their median time constant, E_inf / E_0 and relaxed
    modulus; None when no point held."""
    import numpy as np

    from maps import scanfile
    u = samples.usable
    ok = u & np.isfinite(samples.relax_time)
    held = ok | (u & ((samples.flags & scanfile.RELAX_UNRESOLVED) != 0))
    if not held.any():
        return None
    line = f"{int(ok.sum())} of {int(held.sum())} holds resolved"
    if ok.any():
        line += (f"; time constant median {np.median(samples.relax_time[ok]):.3g} s, E_inf / E_0 median "
                 f"{np.nanmedian(samples.relaxed_ratio[ok]):.3g}")
        r = samples.relaxed_modulus[ok & np.isfinite(samples.relaxed_modulus)]
        if len(r):
            line += f", relaxed modulus median {np.median(r):.4g} kPa"
    return line


def height_view(h, x, y, z, *, imported: bool):
    """The surface height map ``h`` (mm) as drawn: its departure from the least-squares
    plane through the measured heights ``z`` at ``x``, ``y`` (mm), in um, + towards the
    probe. Returns (that map, its label, a caption giving the plane's tilt and slopes);
    ValueError when no plane can be fitted.

    The sign: a scan's stored height is the stage Z of contact, and stage +Z moves into
    the sample (the probe descends to surface_z + depth), so a point nearer the probe has
    a smaller Z; an import's is the height along the outward normal, + towards the probe."""
    from maps import views
    from maps.stiffness import StiffnessMap

    from .figures import fmt_number
    plane = views.fit_plane(x, y, z)
    dep, plane = views.plane_departure(h, plane)
    sign = 1.0 if imported else -1.0
    H = StiffnessMap(h.x, h.y, sign * dep * 1000.0, {k: v for k, v in h.metadata.items() if k == "coordinates"})
    u, v = ("u", "v") if imported else ("X", "Y")
    what = "height" if imported else "stage Z"
    caption = (f"fitted plane (least squares, {plane.points} heights): tilt {plane.tilt_deg:.3f} deg, its {what} "
               f"{fmt_number(1000 * plane.slope_x, '{:+.1f}')} um/mm along {u}, "
               f"{fmt_number(1000 * plane.slope_y, '{:+.1f}')} um/mm along {v}")
    return H, "height above the fitted plane (um), + towards the probe", caption


def sample_line(path) -> str:
    """The sample as the file names it (``/entry/sample``: its name and description),
    or "" when it has neither."""
    from maps import scanfile
    d = scanfile.read_description(path, "sample") or {}
    name, text = str(d.get("name", "")).strip(), str(d.get("description", "")).strip()
    return name + (f" ({text})" if text and text != name else "") if name else text
