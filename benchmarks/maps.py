"""Map building: 10^4 samples to a 0.1 mm map in <= 1 s and 10^5 in <= 10 s, beside
scipy.interpolate.griddata (cubic) on the same data in the same run."""
from __future__ import annotations

import sys
import time

import numpy as np

import maps
from stage.sim.phantom import Inclusion, Phantom

from ._common import report


def samples(n_side: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    L = float(n_side - 1)
    incs = tuple(Inclusion((float(x), float(y)), 10.0, 0.5)
                 for x in np.linspace(10, L - 10, 4) for y in np.linspace(10, L - 10, 4))
    ph = Phantom(size_mm=(L, L, 15.0), inclusions=incs, seed=seed)
    X, Y = np.meshgrid(np.arange(n_side, dtype=float), np.arange(n_side, dtype=float))
    k = ph.stiffness(X, Y) + rng.normal(0, 0.01, X.shape)
    return X.ravel(), Y.ravel(), k.ravel()


def main(quick: bool = False) -> bool:
    from scipy.interpolate import griddata
    ok = True
    print("maps: samples on a 1 mm lattice -> 0.1 mm map (RectBivariateSpline) vs griddata cubic")
    for n_side, target in ((100, 1.0), (316, 10.0))[: 1 if quick else 2]:
        x, y, k = samples(n_side)
        t0 = time.perf_counter()
        m = maps.build_map(x, y, k, spacing_mm=0.1)
        t = time.perf_counter() - t0
        X, Y = np.meshgrid(m.x, m.y)
        t0 = time.perf_counter()
        g = griddata(np.column_stack([x, y]), k, (X, Y), method="cubic")
        tb = time.perf_counter() - t0
        diff = np.nanmax(np.abs(g - m.stiffness))
        ok &= report(f"{len(k):.0e} samples -> {m.stiffness.size:.1e} px", f"{t:.3f} s", f"{tb:.3f} s", tb / t,
                     f"<= {target:g} s", t <= target)
        print(f"      (max |map - griddata| {diff:.3f} N/mm: the spline smooths the noise griddata keeps)")
    return ok


if __name__ == "__main__":
    sys.exit(0 if main("--quick" in sys.argv) else 1)
