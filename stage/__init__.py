"""Hardware: the Stage and LoadCells interfaces, the simulated rig, and the GRBL 1.1 and
LC3 serial drivers."""
from .base import Limits, LoadCells, Stage
from .errors import (GrblError, HardwareError, LimitError, LoadCellError, StageAlarm, StageDisconnected,
                     StageError, StageTimeout)
from .grbl import GrblStage
from .lc3 import Lc3LoadCells
from .motion import MotionModel
from .phantom import Inclusion, Phantom
from .rig import LoadCellModel, SimRig
from .sim import SimLoadCells, SimStage

__all__ = ["GrblError", "GrblStage", "HardwareError", "Inclusion", "Lc3LoadCells", "LimitError", "Limits",
           "LoadCellError", "LoadCellModel", "LoadCells", "MotionModel", "Phantom", "SimLoadCells", "SimRig",
           "SimStage", "Stage", "StageAlarm", "StageDisconnected", "StageError", "StageTimeout"]
