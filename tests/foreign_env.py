"""A small env written outside heli_torch's conventions of construction: it takes no
arguments (no ``dt``, no ``max_episode_steps``) and has no ``dt`` attribute; it steps
the crude model 0.02 s per action. eval.py must fly it with no extra flags."""

import gymnasium as gym
import numpy as np
import torch

from heli_torch.dynamics import CrudeModel


class ForeignHeli(gym.Env):
    observation_space = gym.spaces.Box(-1e5, 1e5, (13,), dtype=np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

    def __init__(self):
        self.model = CrudeModel()
        self.x = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        x = np.zeros(13)
        x[2], x[6] = -10.0, 1.0
        if options and "state" in options:
            x = np.asarray(options["state"], dtype=np.float64)
        self.x = torch.as_tensor(x, dtype=torch.float64)
        return self.x.numpy().astype(np.float32), {}

    def step(self, action):
        u = torch.as_tensor(np.clip(np.asarray(action, dtype=np.float64), -1, 1))
        self.x = self.model.step(self.x, u, 0.02, substeps=2)
        crashed = bool(self.x[2] > 0)
        return self.x.numpy().astype(np.float32), 0.0, crashed, False, {}
