"""pdcouple: peridynamics where cracks grow, finite elements elsewhere, in one PETSc system.

The coupling of Zaccariotto et al. (2018) on dolfinx meshes authored in gmsh:
PD nodes are the vertices of a physical group, bonds are trusses injected into
the same PETSc matrix that dolfinx assembles the continuum into.
"""

# first: PETSc reads the command line only if it starts with it (pdcouple/_command_line.py)
from . import _command_line  # noqa: F401, I001
from .bcs import BodyForce, Dirichlet, NodalForce, Traction
from .domain import Domain, mesh_from_script, read_mesh
from .errors import (
    BoundaryConditionError,
    ConvergenceError,
    FamilyError,
    MaterialError,
    MeshError,
    PdcoupleError,
    PdcoupleWarning,
    run_program,
)
from .laws import PMB, Bilinear, Elastic
from .linear import LinearProblem
from .material import Material, critical_stretch, micromodulus, pd_poisson_ratio
from .model import ALL, CoupledModel
from .nonlinear import DamageProblem
from .stepping import LoadStepper, StepControl

__all__ = [
    "ALL",
    "Bilinear",
    "BodyForce",
    "DamageProblem",
    "Elastic",
    "LoadStepper",
    "PMB",
    "StepControl",
    "BoundaryConditionError",
    "ConvergenceError",
    "CoupledModel",
    "Dirichlet",
    "Domain",
    "FamilyError",
    "LinearProblem",
    "Material",
    "MaterialError",
    "MeshError",
    "NodalForce",
    "PdcoupleError",
    "run_program",
    "PdcoupleWarning",
    "Traction",
    "critical_stretch",
    "mesh_from_script",
    "micromodulus",
    "pd_poisson_ratio",
    "read_mesh",
]
__version__ = "0.1.0"
