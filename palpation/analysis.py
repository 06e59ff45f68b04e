"""How a scan file's inclusions are found: one place for every command.

A file's samples are of one of two kinds, and the detector is given what that kind has:
- a raster scan's lattice (its samples on the grid: the stiffness, or the Hertz modulus
  of each ramp that has one);
- scattered points: an import's records, an adaptive scan's probes, a sliding scan's
  estimates where each ramp was taken. Candidates come from the posterior map, and the
  balls are fitted to the points themselves; the modulus is not offered on them.

``detect_file`` runs the detector as the scan engine would on the file's samples;
``file_detections`` gives what a picture or a report shows: the detections the file
stores, else those ``detect_file`` finds, else none and why (``Detections.reason``)."""
from __future__ import annotations

from dataclasses import dataclass

from .errors import BadInput


@dataclass
class Detections:
    """What a file's map shows as its inclusions.

    found : the inclusions (a ``maps.DetectionResult`` when just detected, a list when
        read from the file), or None when none could be looked for.
    source : "stored" (the file's own ``/entry/inclusions``), "detected" (found now, as
        the engine finds them), or "none".
    reason : why there are none (``found`` is None), else None.
    """

    found: object
    source: str
    reason: str | None = None


def sample_kind(path, meta=None) -> str:
    """ "lattice" (a raster scan) or "scattered" (an import, an adaptive or a sliding scan):
    the file's own strategy decides, whatever config later gives the parameters."""
    from maps import scanfile

    from .run import is_imported
    from .stored import file_config
    meta = scanfile.read_meta(path) if meta is None else meta
    if is_imported(meta):
        return "scattered"
    own = file_config(path, strict=False)
    return "scattered" if own.scan.strategy in ("adaptive", "sliding") else "lattice"


def detect_file(path, cfg, params=None, *, signal: str | None = None, m=None, samples=None, meta=None):
    """Detect the inclusions of scan file ``path`` from its samples, with ``cfg``'s
    ``[detect]`` (``params`` overriding them) on ``signal`` (default ``[detect] signal``),
    as the scan engine detects them (see the module docstring). ``m``, ``samples``,
    ``meta``: the file's map, samples and metadata when the caller has them.

    Returns a ``maps.DetectionResult``. BadInput (one line, naming the file) when the
    file cannot be detected in: too few usable samples, the modulus asked of scattered
    points, or a field too small to tell an inclusion from the tissue."""
    import maps
    from maps import scanfile

    from .run import detect_on_signal
    meta = scanfile.read_meta(path) if meta is None else meta
    s = scanfile.read_samples(path) if samples is None else samples
    m = maps.load(path) if m is None else m
    u = s.usable
    if u.sum() < 9:
        raise BadInput(f"{path}: only {int(u.sum())} usable samples; detection needs at least 9")
    signal = signal or cfg.detect.signal
    params = cfg.detect_params() if params is None else params
    try:
        if sample_kind(path, meta) == "scattered":
            if signal == "modulus":
                raise BadInput(f"{path}: detection on the modulus needs a raster scan's lattice of ramps; "
                               f"{_scattered_what(path, meta)} are scattered and detected on their stiffness: "
                               "use --signal stiffness")
            x, y = s.places   # where each was taken
            return maps.detect_inclusions(m, params, scattered=(x[u], y[u], s.stiffness[u]))
        return detect_on_signal(m, s, cfg, params, signal=signal)
    except ValueError as exc:   # a field too small, or too flat, to detect in
        raise BadInput(f"{path}: {exc}") from None


def _scattered_what(path, meta) -> str:
    from .run import is_imported
    from .stored import file_config
    if is_imported(meta):
        return "an import's records"
    strategy = file_config(path, strict=False).scan.strategy
    return f"the points of {'an' if strategy[0] in 'aeiou' else 'a'} {strategy} scan"


def file_detections(path, m=None, *, signal: str | None = None) -> Detections:
    """The inclusions a picture, a report or a comparison of ``path`` shows: those the
    file stores (``source`` "stored"); else found now by ``detect_file`` with the file's
    own ``[detect]`` (an import's: the defaults), on ``signal`` ("detected"); else none,
    with the reason ("none")."""
    import maps
    from maps import plots

    from . import config
    from .run import is_imported
    from .stored import file_config
    m = maps.load(path) if m is None else m
    if m.inclusions is not None:
        return Detections(list(m.inclusions), "stored")
    if plots.is_line(m):
        return Detections(None, "none", "a one-line map (the detector needs a 2-D field)")
    meta = maps.read_meta(path)
    cfg = config.defaults() if is_imported(meta) else file_config(path, strict=False)
    try:
        return Detections(detect_file(path, cfg, signal=signal, m=m, meta=meta), "detected")
    except BadInput as exc:
        return Detections(None, "none", str(exc).split(": ", 1)[-1])
