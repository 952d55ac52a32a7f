"""surfkf: physically-based and probabilistic surface reconstruction and Kalman fusion of range scans.

Implements Szeliski & Terzopoulos, *Physically-based and probabilistic models for computer vision*.
The package imports fast: numerical modules load on first use.  Main entry points::

    from surfkf import fit_surface, Fuser, FuseSettings, map_estimate, posterior_variance
"""

from importlib import import_module

from .errors import (  # noqa: F401 - the public error types
    ConvergenceError,
    FormatError,
    InputError,
    MissingInputError,
    ResumeError,
    SurfkfError,
)

__version__ = "0.1.0"

_LAZY = {
    "fit_surface": "surfkf.fit",
    "FitResult": "surfkf.fit",
    "Fuser": "surfkf.fuse",
    "FuseSettings": "surfkf.fuse",
    "TriMesh": "surfkf.surface",
    "MapSolver": "surfkf.solve",
    "map_estimate": "surfkf.solve",
    "map_system": "surfkf.solve",
    "InformationKalmanFilter": "surfkf.kalman",
    "LagrangianDynamics": "surfkf.dynamics",
    "posterior_variance": "surfkf.variance",
    "sample_posterior": "surfkf.sampling",
    "sample_prior": "surfkf.sampling",
    "make_template": "surfkf.templates",
}

__all__ = ["SurfkfError", "InputError", "FormatError", "MissingInputError", "ConvergenceError", "ResumeError",
           "__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'surfkf' has no attribute {name!r}")
