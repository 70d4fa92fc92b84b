"""``HeliEnv``: one simulated helicopter as a gymnasium environment ("HeliTorch-v0").

Observation: the measured (estimator-like, noisy) state, ``Box(13,)`` float32 in the
:mod:`heli_torch.state` convention. Action: ``Box(-1, 1, (4,))`` float32, held for
``dt`` seconds (the control period; physics substeps at ``config.physics_hz``).
Reward: a hover-holding cost at the start point,
``-(|p - p_0|^2 + 0.1 |v|^2 + 0.1 |w|^2 + |u - u_trim|^2 / 10)``, only so that the env
is complete; learning code uses its own costs. ``terminated`` on a crash (true flag),
``truncated`` after ``max_episode_steps``. ``info``: ``rotor_speed`` (measured),
``crashed``, ``landed``, ``time``, ``true_state``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ..state import STATE_DIM
from .config import SimConfig
from .simulator import HeliSim

__all__ = ["HeliEnv"]


class HeliEnv(gym.Env):
    """Args:
    config: the simulator's world (default :class:`SimConfig`).
    dt: control period in s (default 0.02, 50 Hz).
    max_episode_steps: truncation horizon.
    start_altitude: default start, level hover at this height (m), trimmed.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        config: SimConfig | dict | None = None,
        dt: float = 0.02,
        max_episode_steps: int = 1000,
        start_altitude: float = 10.0,
    ):
        super().__init__()
        if isinstance(config, dict):
            config = SimConfig.from_dict(config)
        self.config = config if config is not None else SimConfig()
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self.dt = float(dt)
        self.max_episode_steps = int(max_episode_steps)
        self.start_altitude = float(start_altitude)
        hi = np.array([1e5] * 3 + [1e3] * 3 + [1.0] * 4 + [1e3] * 3, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-hi, hi, (STATE_DIM,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.sim: HeliSim | None = None
        self._steps = 0

    def _obs(self) -> tuple[np.ndarray, dict[str, Any]]:
        m = self.sim.measure()
        obs = np.clip(m["state"][0].detach().cpu().numpy(), self.observation_space.low, self.observation_space.high)
        obs = obs.astype(np.float32)
        info = {
            "rotor_speed": float(m["rotor_speed"][0]),
            "crashed": bool(self.sim.crashed[0]),
            "landed": bool(self.sim.landed[0]),
            "time": float(self.sim.time),
            "true_state": self.sim.state[0].cpu().numpy(),
        }
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        """``options``: ``state`` (13,) start state, ``rotor_speed`` (float, rad/s),
        ``action`` (4,) the servo positions to start in equilibrium with (default trim),
        ``engine_on`` (bool, default the config's: ``False`` starts an autorotation)."""
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = set(options) - {"state", "rotor_speed", "action", "engine_on"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; expected among ['action', 'engine_on', 'rotor_speed', 'state']")
        if self.sim is None or seed is not None:
            sim_seed = int(self.np_random.integers(0, 2**31 - 1))
            self.sim = HeliSim(self.config, batch_size=1, seed=sim_seed)
        act = options.get("action")
        act = None if act is None else torch.as_tensor(np.asarray(act, dtype=np.float64)).reshape(1, 4)
        om = options.get("rotor_speed")
        if "state" in options:
            x0 = torch.as_tensor(np.asarray(options["state"], dtype=np.float64)).reshape(1, STATE_DIM)
        else:
            x0 = torch.zeros(1, STATE_DIM, dtype=torch.float64)
            x0[0, 2] = -self.start_altitude
            x0[0, 6] = 1.0
            tr = self.sim.trim(x0, rotor_speed=om)
            x0, act = tr.state, tr.action if act is None else act
        self.sim.engine_on = bool(options.get("engine_on", self.config.rotor_speed.engine_on))
        self.sim.reset(x0, rotor_speed=om, action=act)
        self._p0 = x0[0, 0:3].clone()
        self._u_trim = self.sim.last_action[0]  # the servo positions it starts in equilibrium with
        self._steps = 0
        return self._obs()

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(4)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        u = torch.as_tensor(np.clip(a, -1.0, 1.0))[None]
        self.sim.step(u, self.dt)
        self._steps += 1
        obs, info = self._obs()
        x = self.sim.state[0]
        cost = (
            float(((x[0:3] - self._p0) ** 2).sum())
            + 0.1 * float((x[3:6] ** 2).sum())
            + 0.1 * float((x[10:13] ** 2).sum())
            + 0.1 * float(((u[0] - self._u_trim) ** 2).sum())
        )
        terminated = info["crashed"]
        truncated = self._steps >= self.max_episode_steps
        return obs, -cost, terminated, truncated, info
