"""The simulated rig, SIMULATION ONLY: a stage and load cells with the real drivers'
constructors and methods (``sim_*`` knobs are the simulation's own), the continuum robot
behind the load cells, the silicone phantom, and simulated probing records of a curved
sample (another robot's data, for the import)."""
from .devices import SimLoadCells, SimStage
from .phantom import PAPER_INCLUSIONS, Inclusion, Phantom, UniformSample
from .rig import LoadCellModel, SimRig, paper_probe_psi

__all__ = ["Inclusion", "LoadCellModel", "PAPER_INCLUSIONS", "Phantom", "SimLoadCells", "SimRig", "SimStage",
           "UniformSample", "paper_probe_psi"]
