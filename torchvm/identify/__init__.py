"""System identification: from a robot's logs to a plant model that tuning can use.

    python -m torchvm.identify LOG.npz [LOG.npz ...] --robot NAME_OR_URDF --out DIR [--validate LOG.npz]
    python -m torchvm.identify.excite --robot ROBOT --out DIR

The pieces, one module each: :mod:`~torchvm.identify.log` (the log format), :mod:`torchvm.plant`
(the model that is fitted, and that :class:`~torchvm.closed_loop.ClosedLoop` simulates: bodies,
payload, friction, armature, actuator), :mod:`torchvm.rigid.inertia` (log-Cholesky: physical
consistency by construction),
:mod:`~torchvm.identify.actuator` (zero-order hold, delay and lag in closed form),
:mod:`~torchvm.identify.fit` (stage 1: inverse-dynamics least squares, identifiability),
:mod:`~torchvm.identify.refine` (stage 2: simulation error), :mod:`~torchvm.identify.pipeline`
(both stages, the result), :mod:`~torchvm.identify.files` (``plant.json`` and ``robot.urdf``) and
:mod:`~torchvm.identify.excite` (excitation trajectories and their tracker).
"""

from .files import PlantFileError, load_plant, save_plant, write_urdf
from .fit import FitSettings, IdentificationError
from ..rigid.inertia import consistency, from_log_cholesky, to_log_cholesky
from .log import Log, LogError, LogRecorder
from .pipeline import Identification, identify, predict_torque
from ..plant import Plant, nominal_plant
from .refine import RefineSettings

__all__ = ["Log", "LogError", "LogRecorder", "Plant", "nominal_plant", "FitSettings", "RefineSettings", "identify",
           "Identification", "IdentificationError", "predict_torque", "load_plant", "save_plant", "write_urdf",
           "PlantFileError", "consistency", "from_log_cholesky", "to_log_cholesky"]
