"""Hardware: the Stage and LoadCells interfaces, the GRBL 1.1 and LC3 serial drivers, and
the simulated rig (``stage.sim``).

The drivers log each recovery of the serial line (a report asked again, a line re-sent)
to the ``stage`` loggers; as a library, ``stage`` leaves it to the application whether
they are shown.
"""
import logging

from .base import Limits, LoadCells, Stage
from .errors import (GrblError, HardwareError, LimitError, LoadCellError, StageAlarm, StageDisconnected,
                     StageError, StageTimeout)
from .grbl import GrblStage
from .lc3 import Lc3LoadCells
from .motion import MotionModel
from .sim import Inclusion, LoadCellModel, Phantom, SimLoadCells, SimRig, SimStage

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["GrblError", "GrblStage", "HardwareError", "Inclusion", "Lc3LoadCells", "LimitError", "Limits",
           "LoadCellError", "LoadCellModel", "LoadCells", "MotionModel", "Phantom", "SimLoadCells", "SimRig",
           "SimStage", "Stage", "StageAlarm", "StageDisconnected", "StageError", "StageTimeout"]
