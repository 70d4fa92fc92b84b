"""Trajectory learning (section 3): the Kalman smoothers of the E-step and the noise
M-step. Import from here or from the modules:

- :mod:`.kalman`: :class:`LinearGaussianSSM`, :class:`SmootherResult`,
  :func:`kalman_smoother` (parallel by default), :func:`rts_smoother` (sequential),
  :func:`information_smoother` (sequential, observations as J_t = H^T H, h_t = H^T y).
- :mod:`.parallel_kalman`: :func:`parallel_smoother`, :func:`associative_scan`.
- :mod:`.extended`: :func:`extended_smoother` (iterated EKS on a manifold),
  :func:`linearize`, :class:`ExtendedSmootherResult`.
- :mod:`.mstep`: :func:`noise_statistics`, :func:`update_process_noise`,
  :func:`update_observation_noise`, :func:`expected_log_likelihood`.
"""

from .extended import (
    ExtendedSmootherResult as ExtendedSmootherResult,
    extended_smoother as extended_smoother,
    linearize as linearize,
)
from .kalman import (
    LinearGaussianSSM as LinearGaussianSSM,
    SmootherResult as SmootherResult,
    information_smoother as information_smoother,
    kalman_smoother as kalman_smoother,
    rts_smoother as rts_smoother,
)
from .mstep import (
    NoiseStatistics as NoiseStatistics,
    expected_log_likelihood as expected_log_likelihood,
    noise_statistics as noise_statistics,
    update_observation_noise as update_observation_noise,
    update_process_noise as update_process_noise,
)
from .parallel_kalman import associative_scan as associative_scan, parallel_smoother as parallel_smoother
