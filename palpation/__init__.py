"""Palpation stiffness mapping: config, scan planner, scan runner and CLI.

The model lives in ``estimator``, the hardware in ``stage``, the scan file and maps in
``maps``; this package ties them into scan jobs.
"""
from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("palpation")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0+unknown"
