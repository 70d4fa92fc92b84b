"""``HeliVectorEnv``: ``num_envs`` simulated helicopters as one gymnasium vector env.

The vector entry point of ``HeliTorch-v0`` (``gymnasium.make_vec("HeliTorch-v0",
num_envs=B, vectorization_mode="vector_entry_point", config=..., dt=...)``): the same
world, observation, action and ``info`` keys as :class:`~.env.HeliEnv`, batched in
one :class:`~.simulator.HeliSim` (so ``B`` helicopters cost about what one does).
``reset(options={"state": (B, 13)})`` starts each at its own state (``(13,)``
broadcasts); ``action`` ``(B, 4)`` / ``rotor_speed`` ``(B,)`` as in ``HeliEnv``.
No autoreset (``metadata["autoreset_mode"]`` is ``DISABLED``): a crashed helicopter
stays frozen and ``terminated`` until the next ``reset``. Reward as ``HeliEnv``'s.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from ..state import STATE_DIM
from .config import SimConfig
from .simulator import HeliSim

__all__ = ["HeliVectorEnv"]


class HeliVectorEnv(gym.vector.VectorEnv):
    """Args: ``num_envs``; ``config``, ``dt``, ``max_episode_steps``, ``start_altitude``
    as :class:`~.env.HeliEnv`."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.DISABLED}

    def __init__(self, num_envs: int = 1, config: SimConfig | dict | None = None, dt: float = 0.02,
                 max_episode_steps: int = 1000, start_altitude: float = 10.0):  # fmt: skip
        if isinstance(config, dict):
            config = SimConfig.from_dict(config)
        self.config = config if config is not None else SimConfig()
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        self.dt = float(dt)
        self.max_episode_steps = int(max_episode_steps)
        self.start_altitude = float(start_altitude)
        hi = np.array([1e5] * 3 + [1e3] * 3 + [1.0] * 4 + [1e3] * 3, dtype=np.float32)
        self.single_observation_space = gym.spaces.Box(-hi, hi, (STATE_DIM,), dtype=np.float32)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.sim: HeliSim | None = None
        self._steps = 0

    def _batch(self, v, n: int, name: str) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(v, dtype=np.float64))
        if t.ndim == 1:
            t = t.expand(self.num_envs, n) if n > 1 else t.reshape(self.num_envs)
        if t.shape[0] != self.num_envs:
            raise ValueError(f"reset option {name!r} must have {self.num_envs} rows, got shape {tuple(t.shape)}")
        return t.clone()

    def _obs(self) -> tuple[np.ndarray, dict[str, Any]]:
        m = self.sim.measure()
        lo, hi = self.single_observation_space.low, self.single_observation_space.high
        obs = np.clip(m["state"].detach().cpu().numpy(), lo, hi).astype(np.float32)
        info = {"rotor_speed": m["rotor_speed"].cpu().numpy(), "crashed": self.sim.crashed.cpu().numpy(),
                "landed": self.sim.landed.cpu().numpy(), "time": np.full(self.num_envs, self.sim.time),
                "true_state": self.sim.state.cpu().numpy()}  # fmt: skip
        return obs, info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        unknown = set(options) - {"state", "rotor_speed", "action", "engine_on"}
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(unknown)}; expected among ['action', 'engine_on', 'rotor_speed', 'state']")
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        if self.sim is None or seed is not None:
            self.sim = HeliSim(self.config, batch_size=self.num_envs, seed=int(self.np_random.integers(0, 2**31 - 1)))
        act = None if options.get("action") is None else self._batch(options["action"], 4, "action")
        om = None if options.get("rotor_speed") is None else self._batch(options["rotor_speed"], 1, "rotor_speed")
        if "state" in options:
            x0 = self._batch(options["state"], STATE_DIM, "state")
        else:
            x0 = torch.zeros(self.num_envs, STATE_DIM, dtype=torch.float64)
            x0[:, 2] = -self.start_altitude
            x0[:, 6] = 1.0
            tr = self.sim.trim(x0, rotor_speed=om)
            x0, act = tr.state, tr.action if act is None else act
        self.sim.engine_on = bool(options.get("engine_on", self.config.rotor_speed.engine_on))
        self.sim.reset(x0, rotor_speed=om, action=act)
        self._p0 = x0[:, 0:3].clone()
        self._u_trim = self.sim.last_action
        self._steps = 0
        return self._obs()

    def step(self, actions):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, 4)
        if not np.all(np.isfinite(a)):
            raise ValueError("actions must be finite")
        u = torch.as_tensor(np.clip(a, -1.0, 1.0))
        self.sim.step(u, self.dt)
        self._steps += 1
        obs, info = self._obs()
        x = self.sim.state
        cost = (((x[:, 0:3] - self._p0) ** 2).sum(-1) + 0.1 * (x[:, 3:6] ** 2).sum(-1) + 0.1 * (x[:, 10:13] ** 2).sum(-1)
                + 0.1 * ((u - self._u_trim) ** 2).sum(-1))  # fmt: skip
        terminated = info["crashed"].copy()
        truncated = np.full(self.num_envs, self._steps >= self.max_episode_steps)
        return obs, (-cost).numpy(), terminated, truncated, info
