"""Scan files, spline stiffness maps, inclusion detection and plots."""
from __future__ import annotations

from .bump import BumpModel
from .detect import Candidate, DetectionResult, DetectParams, Inclusion, detect_inclusions
from .scoring import score
from .scanfile import ScanFileError, read_meta, read_samples
from .stiffness import StiffnessMap, build_map, layer_map


def load(path) -> StiffnessMap:
    """Load the stiffness map of a scan file.

    Returns the stored /entry/map (with the stored detections, if any); a file without
    a map (an interrupted scan) gets one built from its samples, not written back
    (``metadata["map_source"] == "samples"``).
    """
    from .scanfile import load_map

    meta = read_meta(path)
    m = load_map(path) if meta["has_map"] else None
    if m is not None:
        m.metadata["map_source"] = "file"
    else:
        s = read_samples(path)
        u = s.usable
        if u.sum() < 4:
            raise ScanFileError(f"{path}: no map stored and only {int(u.sum())} usable samples to build one")
        try:
            m = build_map(s.x[u], s.y[u], s.stiffness[u])
        except ValueError as exc:
            raise ScanFileError(f"{path}: no map stored, and none can be built from its samples: {exc}") from None
        m.metadata["map_source"] = "samples"
    m.metadata.update({k: meta[k] for k in ("status", "start_time", "end_time", "program_name", "version")})
    m.metadata["sim"] = meta["sim"]
    return m


def load_surface(path) -> StiffnessMap | None:
    """The measured surface height map of a scan file (values in ``.stiffness``: the stage
    Z of contact, mm), or None when the scan did not search the surface."""
    from .scanfile import load_surface as _load
    return _load(path)


__all__ = ["BumpModel", "Candidate", "DetectParams", "DetectionResult", "Inclusion", "ScanFileError", "StiffnessMap",
           "build_map", "detect_inclusions", "layer_map", "load", "load_surface", "read_meta", "read_samples", "score"]
