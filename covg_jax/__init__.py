"""covg-jax: CoVG-MPC visual servoing of a wheeled robot with a pan-tilt camera, in JAX.

The package is layered by role (docs/architecture.md; checked in CI by import-linter):
``model`` (camera, kinematics, lidar, scene, depth) < ``solvers`` (QP) < ``control`` (allocation,
VICG, guidance, MPC, ADP, the CoVG-MPC step, baselines, the controller registry) < ``bundle`` /
``bag`` (data formats) < ``sim`` (episodes, faults, scenes, sweeps, scoring, figures) <
``deploy`` (guard, OnlineController, loop, replay) and ``learn`` (training, checkpoints) <
``studies`` (paper A reproduction, robustness) < ``cli``; ``nmpc`` is paper B beside ``control``;
``config`` and ``names`` sit at the bottom.

The flat module paths of before the layout (``covg_jax.camera``, ``covg_jax.train``, ...) still
import, as the moved modules themselves, with a DeprecationWarning.
"""

import importlib
import importlib.abc
import importlib.util
import os
import sys
import warnings

__version__ = "0.1.0"

# JAX's CPU LAPACK kernels (eigh: the critic's matrix exponential, eq. 46) run on scipy's OpenBLAS.
# With OpenBLAS's own thread pool (> 1 thread), LAPACK calls that XLA runs concurrently, or that
# overlap NumPy's BLAS, can corrupt OpenBLAS's buffers and return wrong numbers (jax-ml/jax#38056,
# #39292, open for jax 0.10.2): seen here as a batch of NaN QP Hessians in one two-worker test run
# and a spurious "did not converge" in another. One OpenBLAS thread unless the user chose a count;
# it takes effect only when NumPy is not loaded yet (the `covg` command, the tests), so a program
# that imports NumPy first should set OPENBLAS_NUM_THREADS=1 itself (docs/conventions.md).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

#: flat module name of before the layout -> its module now
MOVED = {
    "camera": "model.camera", "kinematics": "model.kinematics", "lidar": "model.lidar", "scene": "model.scene",
    "depth": "model.depth", "numerics": "model.numerics", "qp": "solvers.qp", "qp_active_set": "solvers.qp_active_set",
    "allocation": "control.allocation", "vicg": "control.vicg", "goal": "control.goal", "guidance": "control.guidance",
    "mpc": "control.mpc", "adp": "control.adp", "spd": "control.spd", "controller": "control.controller",
    "controllers": "control.controllers", "planning": "control.planning", "baselines": "control.baselines",
    "faults": "sim.faults", "scene_sampler": "sim.scene_sampler", "sweep": "sim.sweep", "plots": "sim.plots",
    "scoring": "sim.scoring", "guard": "deploy.guard", "loop": "deploy.loop", "train": "learn.train",
    "checkpoint": "learn.checkpoint", "reproduce": "studies.reproduce", "robustness": "studies.robustness",
    "qp_problems": "studies.qp_problems", "qp_collect": "studies.qp_collect",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """``import covg_jax.<old>`` gives the module at its new path (the same object: patching one
    patches the other)."""

    def find_spec(self, fullname, path=None, target=None):
        head, _, rest = fullname.partition(".")
        if head != __name__ or rest.partition(".")[0] not in MOVED:
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        rest = spec.name.split(".", 1)[1]
        first, _, tail = rest.partition(".")
        new = f"{__name__}.{MOVED[first]}" + (f".{tail}" if tail else "")
        warnings.warn(f"{spec.name} moved to {new}", DeprecationWarning, stacklevel=2)
        return importlib.import_module(new)

    def exec_module(self, module):
        pass


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())


def __getattr__(name):  # ``from covg_jax import camera`` (the old flat import) as well
    if name in MOVED:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
