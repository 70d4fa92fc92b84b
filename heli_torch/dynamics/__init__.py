"""Dynamics models: the shared interface, the crude model, its identification."""

from .base import DynamicsModel as DynamicsModel, rigid_body_derivative as rigid_body_derivative, rk4_step as rk4_step
from .crude import (
    CrudeModel as CrudeModel,
    TimeVaryingCrudeModel as TimeVaryingCrudeModel,
    DEFAULT_PARAMS as DEFAULT_PARAMS,
    DEFAULT_ROTOR_PARAMS as DEFAULT_ROTOR_PARAMS,
    PARAM_NAMES as PARAM_NAMES,
    ROTOR_PARAM_NAMES as ROTOR_PARAM_NAMES,
    NOMINAL_ROTOR_SPEED as NOMINAL_ROTOR_SPEED,
    crude_accel as crude_accel,
    crude_features as crude_features,
)
from .identify import (
    IdentificationResult as IdentificationResult,
    identify as identify,
    load_params as load_params,
    multistep_prediction_error as multistep_prediction_error,
    one_step_error as one_step_error,
)
