"""Regenerate the documentation's pictures (docs/figures/) with the commands a user runs.

    python docs/make_figures.py

About two minutes on the simulated rig. Every picture is what the named command writes;
the photo for the overlay and the Fig. 10 data are synthetic (the simulated rig has no
camera and no kinematic error to measure), made here with a seeded generator."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
OUT = HERE / "figures"


def palpation(*args):
    cmd = [sys.executable, "-m", "palpation", *map(str, args)]
    print("$ palpation", " ".join(map(str, args)))
    subprocess.run(cmd, check=True, cwd=OUT, stdout=subprocess.DEVNULL)


def synthetic_photo(path: Path):
    """A picture of a pale strip 62 x 20 mm on a dark table, 10 px/mm, 4 mm margins."""
    import matplotlib.image as mpimg
    h, w = 280, 700
    img = np.empty((h, w, 3))
    img[:] = (0.18, 0.2, 0.22)
    img[40:240, 40:660] = (0.92, 0.86, 0.74)
    yy, xx = np.mgrid[0:h, 0:w]
    img *= (0.9 + 0.1 * np.cos((xx - w / 2) / w * np.pi))[..., None]   # the lamp's fall-off, smooth
    mpimg.imsave(path, np.clip(img, 0, 1))
    return "-4,66,-4,24"   # the photo's edges in stage mm


def live_view(scan: Path, picture: Path):
    """The live view of a scan caught at about 40 %, while it runs."""
    from palpation import watch
    from maps.plots import save_figure
    slow = OUT / "slow.toml"
    slow.write_text("[sim]\ntime_scale = 0.03\n")
    proc = subprocess.Popen([sys.executable, "-m", "palpation", "scan", str(slow), "-o", str(scan), "--force",
                             "--no-plot"], cwd=OUT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        while True:
            time.sleep(0.5)
            try:
                snap = watch.snapshot(scan)
            except Exception:   # not created yet
                continue
            if snap.n_done >= 0.4 * snap.total:
                break
        save_figure(watch.draw(snap), picture)
    finally:
        proc.wait()
    slow.unlink()


def contact_fit(picture: Path):
    """A ramp of a Hertzian sample (100 kPa under a 1 mm tip, the rig's noise), the Hertz
    fit with its contact point free, and the slope from a 5-sigma threshold contact."""
    from maps.contact import fit_hertz, hertz_force
    from maps.plots import plot_contact_fit
    rng = np.random.default_rng(23)
    d = np.linspace(0.0, 1.2, 120)
    f = hertz_force(d, 100.0, 0.3, tip_radius_mm=1.0) + rng.normal(0, 0.004, d.size)
    hz = fit_hertz(d, f, tip_radius_mm=1.0, noise_n=0.004)
    plot_contact_fit(d, f, hz, threshold_n=5 * 0.004, tip_radius_mm=1.0, path=picture)


def modulus_map():
    """The demo strip as a Hertzian sample (the default 0.75 mm tip as a sphere), its
    inclusions found on the Hertz modulus map (``[detect] signal = "modulus"``)."""
    (OUT / "hertz.toml").write_text('[sim.phantom]\ncontact = "hertz"\n\n[detect]\nsignal = "modulus"\n')
    palpation("scan", "hertz.toml", "-o", "hertz.h5", "--force", "--no-plot")
    palpation("show", "hertz.h5", "--kind", "heatmap", "-o", "modulus_heatmap.png")
    for junk in ("hertz.toml", "hertz.h5"):
        (OUT / junk).unlink(missing_ok=True)


def main():
    OUT.mkdir(exist_ok=True)
    rng = np.random.default_rng(15)
    palpation("scan", "--dry-run", "--plot", "plan.png")
    palpation("scan", "-o", "demo.h5", "--force")
    for kind in ("surface", "heatmap", "path", "height"):
        palpation("show", "demo.h5", "--kind", kind, "-o", f"{kind}.png")
    palpation("show", "demo.h5", "--kind", "std", "--points", "-o", "std.png")
    palpation("show", "demo.h5", "--kind", "profile", "--y", "10", "--points", "-o", "profile.png")
    extent = synthetic_photo(OUT / "photo.png")
    palpation("show", "demo.h5", "--kind", "overlay", "--photo", "photo.png", "--photo-extent-mm", extent,
              "-o", "overlay.png")
    palpation("analyze", "--theta-l", "60", "--delta", "30", "--plot", "fig6.png")
    d = np.linspace(30, 150, 13)
    a = (d + 15.2) / 1.169 + rng.normal(0, 0.15, len(d))
    (OUT / "kinematics.csv").write_text("desired_deg,actual_deg\n" + "".join(f"{x:.2f},{y:.3f}\n" for x, y in zip(d, a)))
    palpation("calibrate", "kinematics", "kinematics.csv", "--plot", "fig10.png")
    palpation("calibrate", "forces", "--sim", "--plot", "fig13.png")
    palpation("report", "demo.h5", "-o", "report.pdf")
    from palpation.report import build_report
    build_report(OUT / "demo.h5")[0].savefig(OUT / "report.png", dpi=80)   # its first page
    live_view(OUT / "live.h5", OUT / "live.png")
    contact_fit(OUT / "contact_fit.png")
    modulus_map()
    for junk in ("demo.h5", "demo.png", "live.h5", "kinematics.csv", "report.pdf", "photo.png"):
        (OUT / junk).unlink(missing_ok=True)
    for p in OUT.glob("*.lock"):
        p.unlink()


if __name__ == "__main__":
    main()
