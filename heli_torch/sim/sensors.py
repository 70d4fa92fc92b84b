"""Estimator-like measurements: the true state plus colored (OU) errors.

A flight recording does not contain the true state but a state estimate. We model
its error per channel as an Ornstein-Uhlenbeck process (see :func:`.wind.ou_update`)
with stationary std and correlation time from :class:`SensorConfig`: position,
velocity (NED), attitude (a body rotation vector, ``q_meas = q * exp(e_att)``, so the
measured quaternion is unit), body rates, and the rotor-speed tachometer. Errors are
drawn from their stationary distribution at reset and advanced once per ``step``.
Constant errors add to them: a gyro bias ``rate_bias`` (rad/s) and an attitude offset
``att_offset_deg`` (a body rotation vector, ``q_meas = q * exp(e_att + offset)``), the
mismatches of a miscalibrated IMU or estimator.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..geometry import quat_exp, quat_mul, quat_normalize
from .config import SensorConfig
from .wind import ou_update

__all__ = ["Sensors"]


class Sensors:
    """Measurement-error state ``e (B, 13)``: pos (3), vel (3), att (3), rate (3), Omega (1)."""

    def __init__(self, cfg: SensorConfig, batch_size: int, generator: torch.Generator, dtype, device):
        self.cfg = cfg
        self.generator = generator
        att = math.radians(cfg.att_std_deg)
        std = [cfg.pos_std] * 3 + [cfg.vel_std] * 3 + [att] * 3 + [cfg.rate_std] * 3 + [cfg.rotor_speed_std]
        tau = [cfg.pos_time] * 3 + [cfg.vel_time] * 3 + [cfg.att_time] * 3 + [cfg.rate_time] * 3 + [cfg.rotor_speed_time]
        if min(std) < 0 or min(tau) < 0:
            raise ValueError(f"sensor stds and correlation times must be >= 0, got {std}, {tau}")
        self.std = torch.tensor(std, dtype=dtype, device=device)
        self.tau = torch.tensor(tau, dtype=dtype, device=device)
        self.err = torch.zeros(batch_size, 13, dtype=dtype, device=device)
        if len(cfg.rate_bias) != 3 or len(cfg.att_offset_deg) != 3:
            raise ValueError(f"rate_bias and att_offset_deg need 3 values, got {cfg.rate_bias}, {cfg.att_offset_deg}")
        self.rate_bias = torch.tensor(cfg.rate_bias, dtype=dtype, device=device)
        self.att_offset = torch.deg2rad(torch.tensor(cfg.att_offset_deg, dtype=dtype, device=device))
        self._biased = bool(self.rate_bias.abs().sum() > 0 or self.att_offset.abs().sum() > 0)

    def reset(self) -> None:
        if self.cfg.enabled:
            self.err = self.std * torch.randn(self.err.shape, generator=self.generator, dtype=self.err.dtype, device=self.err.device)

    def step(self, dt: float) -> None:
        if self.cfg.enabled:
            self.err = ou_update(self.err, self.std, self.tau, dt, self.generator)

    def measure(self, x: Tensor, omega: Tensor) -> dict[str, Tensor]:
        """``{"state": (B, 13), "rotor_speed": (B,)}`` as a recording would hold them."""
        if not self.cfg.enabled:
            return {"state": x.clone(), "rotor_speed": omega.clone()}
        e = self.err
        if self._biased:  # constant errors on top of the colored ones
            e = torch.cat((e[..., 0:6], e[..., 6:9] + self.att_offset, e[..., 9:12] + self.rate_bias, e[..., 12:]), -1)
        q = quat_normalize(quat_mul(x[..., 6:10], quat_exp(e[..., 6:9])))
        state = torch.cat((x[..., 0:6] + e[..., 0:6], q, x[..., 10:13] + e[..., 9:12]), -1)
        return {"state": state, "rotor_speed": omega + e[..., 12]}
