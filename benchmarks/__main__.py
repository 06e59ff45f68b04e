"""Run the benchmarks: ``python -m benchmarks [names...] [--quick]``.

Each benchmark prints its figures beside a simple baseline measured in the same run,
and the ratio; the exit code is 1 if any target is missed. The estimator benchmark pins
itself to one core (its targets are per core).
"""
from __future__ import annotations

import importlib
import sys

ALL = ["estimator", "scan", "surface", "maps", "scattered", "detection", "calibration", "integrity", "importing", "adaptive", "sliding", "mechanics", "modulus", "memory",
       "firmware"]


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    quick = "--quick" in argv
    names = [a for a in argv if not a.startswith("-")] or ALL
    ok = True
    for name in names:
        try:
            mod = importlib.import_module(f"benchmarks.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"benchmarks.{name}":
                print(f"{name}: no such benchmark (have: {', '.join(ALL)})")
                ok = False
                continue
            raise
        ok &= bool(mod.main(quick=quick))
        print()
    print("all targets met" if ok else "some targets missed")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
