"""Estimator-like measurements: the true state plus colored (OU) errors.

A flight recording does not contain the true state but a state estimate. We model
its error per channel as an Ornstein-Uhlenbeck process (see :func:`.wind.ou_update`)
with stationary std and correlation time from :class:`SensorConfig`: position,
velocity (NED), attitude (a body rotation vector, ``q_meas = q * exp(e_att)``, so the
measured quaternion is unit), body rates, and the rotor-speed tachometer. Errors are
drawn from their stationary distribution at reset and advanced once per ``step``.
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
        q = quat_normalize(quat_mul(x[..., 6:10], quat_exp(e[..., 6:9])))
        state = torch.cat((x[..., 0:6] + e[..., 0:6], q, x[..., 10:13] + e[..., 9:12]), -1)
        return {"state": state, "rotor_speed": omega + e[..., 12]}
