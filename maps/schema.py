"""What each dataset of a scan file means, in words: every dataset carries a
``description`` attribute (a dataset that also has ``long_name`` keeps it), so a file
opened in HDFView, h5dump or h5py explains itself without this project.

``describe(f)`` writes them; the scan file calls it whenever it creates or rewrites a
file. Keys are paths below ``/entry``; an earlier detection run
(``detection_runs/run_NNN/...``) reads as the current detections' (``inclusions/...``).
A dataset with a ``long_name`` and no entry here takes its ``long_name`` as its
description."""
from __future__ import annotations

import re

_DETECTION = {
    "center_mm": "fitted centre (x, y) of each detected inclusion, stage mm",
    "x_std_mm": "standard error of each fitted centre's x, mm",
    "y_std_mm": "standard error of each fitted centre's y, mm",
    "diameter_mm": "fitted ball diameter of each detected inclusion, mm",
    "diameter_std_mm": "standard error of each fitted diameter, mm",
    "depth_mm": "fitted depth of each inclusion (surface to the ball's top), mm",
    "depth_std_mm": "standard error of each fitted depth, mm",
    "peak_n_per_mm": "highest stiffness over each inclusion's ball, N/mm",
    "peak_kpa": "highest Hertz modulus over each inclusion's ball, kPa (NaN when found on the stiffness)",
    "contrast": "each inclusion's peak over the background beneath it (a ratio, no unit)",
    "area_mm2": "area of each fitted ball's outline, pi diameter^2 / 4, mm^2",
    "snr": "each inclusion's matched-filter significance, in sigmas of the sample noise",
    "background_n_per_mm": "the tissue's background stiffness the detections stand out of, N/mm",
    "noise_n_per_mm": "the sample noise of the stiffness (robust, from the background alone), N/mm",
    "background_kpa": "the tissue's background Hertz modulus, kPa",
    "noise_kpa": "the sample noise of the Hertz modulus, kPa",
    "parameters/threshold_sigma": "detection parameter: the significance an inclusion needs, sigmas",
    "parameters/candidate_sigma": "detection parameter: the significance from which a peak is a candidate, sigmas",
    "parameters/min_diameter_mm": "detection parameter: the smallest fitted diameter reported, mm",
    "parameters/max_diameter_mm": "detection parameter: the largest fitted diameter a ball may have, mm",
    "parameters/max_depth_mm": "detection parameter: the deepest fitted depth a ball may have, mm",
    "parameters/trend_mm": "detection parameter: the length over which the background's trend is taken, mm",
    "parameters/background_mm": "detection parameter: the size of the window the background is estimated in, mm",
    "parameters/layer_mm": "detection parameter: the tissue layer's thickness the bump model assumes, mm (0: none)",
}

DESCRIPTIONS: dict[str, str] = {
    "status": "state of the scan: running, complete, or interrupted with the reason",
    "start_time": "when the scan began (UTC, ISO 8601)",
    "end_time": "when the scan ended (UTC, ISO 8601; empty while it runs)",
    "program_name": "the program that wrote the file (its version in @version)",
    "config": "the scan's configuration as the user gave it (TOML text)",
    "config_resolved": "the configuration that ran: every key, defaults included (TOML text)",
    "instrument/name": "the instrument: the continuum robot, its stage and its load cells",
    "instrument/description": "what the instrument is and how it senses force",
    "instrument/robot/description": "the continuum robot and its intrinsic force sensing",
    "instrument/probe/baseline": "how each ramp's free (no contact) actuation forces were taken ([probe] baseline)",
    "instrument/probe/on_force_limit": "what a ramp does at the force limit ([probe] on_force_limit)",
    "instrument/probe/surface": "how the surface was found: 'search' (probed at each point) or 'fixed'",
    "instrument/stage/driver": "the stage driver: sim, grbl or ...",
    "instrument/stage/port": "the stage's serial port (a pyserial URL; empty for the simulated rig)",
    "instrument/stage/firmware_version": "the stage controller's firmware as it announced itself",
    "instrument/stage/home": "how the stage was homed before the scan",
    "instrument/load_cells/description": "the load cells that read the three actuation forces",
    "instrument/load_cells/driver": "the load cell driver: sim or a serial protocol",
    "instrument/load_cells/port": "the load cells' serial port (a pyserial URL; empty for the simulated rig)",
    "instrument/load_cells/firmware_version": "the load cells' firmware as it announced itself",
    "sample/name": "the sample's name ([sample] name)",
    "sample/description": "the sample in the user's words ([sample] description)",
    "sample/type": "the NeXus sample type",
    "sim/center_mm": "simulation truth: each embedded ball's centre (x, y), stage mm",
    "sim/diameter_mm": "simulation truth: each embedded ball's diameter, mm",
    "sim/depth_mm": "simulation truth: each embedded ball's depth below the surface, mm",
    "sim/size_mm": "simulation truth: the phantom's size (x, y, thickness), mm",
    "sim/youngs_modulus_mpa": "simulation truth: the phantom's silicone Young's modulus, MPa",
    "sim/phantom_json": "simulation truth: the whole simulated phantom (JSON)",
    "source/source_json": "the imported records: their file, checksum and how they were read (JSON)",
    "map/fallbacks": "each fallback the map's build took, one line of text each: what happened, where or why, "
                     "and its figures (empty: none; StiffnessMap.metadata['fallbacks'])",
    "surface/fallbacks": "each fallback the surface height map's build took, one line of text each (empty: none)",
}
for _axis in "xyz":
    DESCRIPTIONS[f"instrument/stage/{_axis}/name"] = f"the stage's {_axis.upper()} axis"
    DESCRIPTIONS[f"instrument/stage/{_axis}/soft_limit_min"] = f"the lowest stage {_axis.upper()} the scan may move to, mm"
    DESCRIPTIONS[f"instrument/stage/{_axis}/soft_limit_max"] = f"the highest stage {_axis.upper()} the scan may move to, mm"
DESCRIPTIONS.update({f"inclusions/{k}": v for k, v in _DETECTION.items()})

_RUN = re.compile(r"^detection_runs/run_\d+/")


def description_of(path: str) -> str | None:
    """The description of the dataset at ``path`` (absolute, or below ``/entry``)."""
    key = path.lstrip("/")
    key = key[len("entry/"):] if key.startswith("entry/") else key
    return DESCRIPTIONS.get(_RUN.sub("inclusions/", key))


def attr_text(obj, key: str, default: str = "") -> str:
    """The text attribute ``key`` of an HDF5 object (h5py gives str, or bytes for a
    fixed-length one), or ``default``."""
    v = obj.attrs.get(key, default)
    return v.decode() if isinstance(v, bytes) else str(v)


def describe(f) -> None:
    """Give every dataset of the open file ``f`` (h5py, writable) its ``description``."""
    import h5py

    def visit(name, obj):
        if not isinstance(obj, h5py.Dataset) or "description" in obj.attrs:
            return
        text = description_of(name)
        if text is None and "long_name" in obj.attrs:
            text = attr_text(obj, "long_name")
        if text is not None:
            obj.attrs["description"] = text
    f.visititems(visit)
