"""Control (paper section 5.3): batched iLQR / control-limited DDP, the tracking cost,
and the receding-horizon controller that flies the learned trajectory.

- :func:`ilqr` -> :class:`ILQRResult` (``ilqr.py``): Gauss-Newton iLQR with box
  constraints (Tassa et al. 2014), per-element regularisation, line search, status.
- :class:`TrackingCost`, :class:`QuadraticValue` (``cost.py``): tangent-space tracking
  cost on states, controls and control rate; quadratic cost-to-go as terminal cost.
- :class:`RecedingHorizonController` (``mpc.py``): full-horizon solve, then a warm-started
  re-solve over a 2 s horizon at every control step.
- :func:`box_qp` (``boxqp.py``): the small box-constrained QPs of the backward pass.
- :func:`maneuver_reference`, :func:`inverse_controls` (``feedforward.py``): a
  hand-specified target with the model's feedforward controls (the paper's baseline).
"""

from .boxqp import BoxQPResult as BoxQPResult, box_qp as box_qp
from .cost import (
    EuclideanSpace as EuclideanSpace,
    HeliStateSpace as HeliStateSpace,
    QuadraticValue as QuadraticValue,
    StateSpace as StateSpace,
    TrackingCost as TrackingCost,
)
from .feedforward import inverse_controls as inverse_controls, maneuver_reference as maneuver_reference
from .ilqr import ILQRResult as ILQRResult, ILQRStatus as ILQRStatus, ilqr as ilqr, linearize_fd as linearize_fd
from .mpc import RecedingHorizonController as RecedingHorizonController
