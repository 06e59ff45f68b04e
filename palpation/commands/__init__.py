"""Handlers of the CLI subcommands, one ``cmd_<name>`` each (``palpation.cli`` looks
them up here), grouped by what they do to scan files: ``scanning`` makes them,
``mapping`` rebuilds what they hold, ``viewing`` reads them, ``bench`` checks the
devices and the model; ``common`` is what the handlers share. Heavy imports stay inside
each handler, so that ``--help`` and a bad option answer at once."""
from .bench import cmd_analyze, cmd_calibrate, cmd_hardware
from .mapping import cmd_detect, cmd_map
from .scanning import cmd_config, cmd_import, cmd_scan, cmd_watch
from .viewing import cmd_compare, cmd_export, cmd_info, cmd_report, cmd_show

__all__ = ["cmd_analyze", "cmd_calibrate", "cmd_compare", "cmd_config", "cmd_detect", "cmd_export", "cmd_hardware",
           "cmd_import", "cmd_info", "cmd_map", "cmd_report", "cmd_scan", "cmd_show", "cmd_watch"]
