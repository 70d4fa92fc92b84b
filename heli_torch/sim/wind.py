"""Wind: a steady NED wind plus Ornstein-Uhlenbeck (first-order Gauss-Markov) gusts.

Each NED axis ``i`` of the turbulence obeys ``dw_i = -w_i / tau dt + sigma_i sqrt(2/tau) dW``,
whose stationary std is ``sigma_i`` and autocorrelation ``exp(-|dt|/tau)`` (a Dryden
spectrum of first order with a fixed time constant instead of ``L / V``). It is
advanced with its exact discretisation ``w <- a w + sigma sqrt(1 - a^2) n``,
``a = exp(-h / tau)``, ``n ~ N(0, 1)``, once per physics substep.
"""

from __future__ import annotations


import torch
from torch import Tensor

from .config import WindConfig

__all__ = ["ou_update", "Wind"]


def ou_update(x: Tensor, std: Tensor, tau: Tensor, dt: float, generator: torch.Generator) -> Tensor:
    """Exact OU step of ``x (B, n)`` over ``dt`` s with stationary ``std (n,)`` and
    correlation times ``tau (n,)`` (``tau = 0``: white, a fresh draw)."""
    a = torch.where(tau > 0, torch.exp(-dt / tau.clamp(min=1e-12)), torch.zeros_like(tau))
    noise = torch.randn(x.shape, generator=generator, dtype=x.dtype, device=x.device)
    return a * x + std * torch.sqrt(1.0 - a * a) * noise


class Wind:
    """Wind of a batch of ``B`` helicopters (same steady wind, independent gusts)."""

    def __init__(self, cfg: WindConfig, batch_size: int, generator: torch.Generator, dtype, device):
        self.cfg = cfg
        self.generator = generator
        self.steady = torch.tensor(cfg.steady, dtype=dtype, device=device).expand(batch_size, 3)
        self.std = torch.tensor(cfg.turbulence_std, dtype=dtype, device=device)
        self.tau = torch.full((3,), cfg.turbulence_time_constant, dtype=dtype, device=device)
        self.gust = torch.zeros(batch_size, 3, dtype=dtype, device=device)
        self._any_gust = any(s > 0 for s in cfg.turbulence_std)

    def reset(self) -> None:
        """Gusts to zero (the trim-consistent start)."""
        self.gust = torch.zeros_like(self.gust)

    def step(self, dt: float) -> None:
        if self._any_gust:
            self.gust = ou_update(self.gust, self.std, self.tau, dt, self.generator)

    @property
    def velocity(self) -> Tensor:
        """Air velocity in NED (m/s), ``(B, 3)``."""
        return self.steady + self.gust if self._any_gust else self.steady


