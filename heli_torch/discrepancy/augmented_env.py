r"""The augmented simulation: a simulator plus the terms discovery found it leaves out.

:class:`AugmentedEnv` is a gymnasium env (registered by id, e.g. ``eval.py
env.id=HeliTorch-Augmented-v0 env.entry_point=heli_torch.discrepancy.augmented_env:AugmentedEnv
env.kwargs.spec=OUT/augmented_env.json``): every step restarts the inner env at the
current state (``reset(options={"state": x})``, the replay's convention, so the terms
correct exactly the map they were identified on), steps it with the action, and adds
the terms' accelerations over the step (:class:`TermCorrection`)::

    x^_{t+1} = env(reset x_t; step u_t)
    a_0      = Phi(x_t, u_t, z_t) c,   a_1 = Phi(x', u_t, z_{t+1}) c + crude(x') - crude(x^_{t+1})
    v_{t+1}  = v^_{t+1} + 1/2 (R(q_t) a_0 + R(q') a_1)_uvw h,    w_{t+1} = w^_{t+1} + 1/2 (a_0 + a_1)_pqr h
    p_{t+1}  = p^_{t+1} + 1/2 (v_{t+1} - v^_{t+1}) h,   q_{t+1} = q^_{t+1} exp(1/2 (w_{t+1} - w^_{t+1}) h + (w_kin - w) h)

(Heun; ``x'`` the prediction with the first-stage correction; ``crude(x') - crude(x^)``
the simulator's own response to the correction through the model's crude part, its
fitted stand-in; ``w_kin`` the sensor terms' corrected rates; hidden states exact under
the hold of their inputs). Deviations: the
inner env's own internal states (rotor speed, servo positions, inflow) restart at its
equilibrium every step, as in the replay the terms were fitted on; the reward is the
inner env's, at its uncorrected state.

The file ``augmented_env.json`` (written by ``diagnose.py model.source=env``)::

    {"kind": "heli_torch.augmented_env", "version": 1, "env": {"id", "entry_point", "kwargs"},
     "model": <augmented_model.json's dict: the crude fit to the simulator + the terms>}
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from ..geometry import quat_exp, quat_mul, quat_normalize, quat_rotate
from ..state import STATE_DIM
from .augmented import AugmentedModel

__all__ = ["AugmentedEnv", "TermCorrection", "ENV_KIND", "write_augmented_env", "register_augmented_env"]

ENV_KIND = "heli_torch.augmented_env"


class TermCorrection:
    """The terms of an :class:`AugmentedModel` (not its crude part) added to a
    simulator's step (module docstring), batched ``(B, .)``."""

    def __init__(self, model: AugmentedModel, dt: float):
        self.model, self.dt = model, float(dt)
        self.z: Tensor | None = None

    def begin(self, x0: Tensor, u0: Tensor, hidden0: Tensor | None = None) -> None:
        """Hidden states at the start: ``hidden0 (B, nh)`` or the equilibrium with ``u0``."""
        m = self.model
        if m.hidden_dim == 0:
            self.z = x0.new_zeros(x0.shape[0], 0)
        elif hidden0 is not None:
            self.z = hidden0.to(x0)
        else:
            self.z = m.extend_state(x0[..., :STATE_DIM], u0)[..., STATE_DIM:]

    def _terms(self, x: Tensor, u: Tensor, z: Tensor) -> tuple[Tensor, Tensor]:
        """Body accelerations of the terms ``(B, 6)`` and their hidden-state rates."""
        m = self.model
        a = x.new_zeros(x.shape[0], 6)
        rates = []
        xa, ur = m.compose(x, u, z)
        for e in m._dynamic_terms():
            own = m._own_inputs(e)
            ae, rate = m.term_accel(e, x if own else xa, u if own else ur, m.hidden_of(e, z))
            a = a + ae
            if rate is not None:
                rates.append(rate)
        return a, (torch.cat(rates, -1) if rates else x.new_zeros(x.shape[0], 0))

    def _kin(self, x: Tensor) -> Tensor:
        """Corrected minus recorded rates the attitude integrates (sensor terms)."""
        w = x[..., 10:13]
        for e in self.model.terms:
            if e["term"].kind == "sensor":
                wk = e["term"].kinematic_rates(x, getattr(self.model, e["buffer"]))
                if wk is not None:
                    w = w + (wk - x[..., 10:13])
        return w - x[..., 10:13]

    def _apply(self, xn: Tensor, dv: Tensor, da: Tensor, dw_kin: Tensor) -> Tensor:
        """``xn`` plus a velocity change ``dv`` (NED), an angular-rate change ``da h`` and
        the attitude turned by the sensor terms' kinematics."""
        h = self.dt
        dq = quat_exp(0.5 * da * h * h + dw_kin * h)
        return torch.cat((xn[..., 0:3] + 0.5 * dv * h, xn[..., 3:6] + dv, quat_normalize(quat_mul(xn[..., 6:10], dq)),
                          xn[..., 10:13] + da * h), -1)  # fmt: skip

    def step(self, x: Tensor, u: Tensor, xn: Tensor) -> Tensor:
        """The corrected next state ``(B, 13)`` from the simulator's ``xn`` after ``x``, ``u``.

        Heun: the terms at the start and at the first-stage end, each rotated to NED with
        its own attitude; at the end the simulator's own response to the correction is
        added through the model's crude part (the simulator's fitted stand-in):
        ``crude(x', u) - crude(x^, u)``, which makes the correction second order."""
        from ..dynamics.crude import crude_accel

        h = self.dt
        x, u, xn = x[..., :STATE_DIM].double(), u.double(), xn[..., :STATE_DIM].double()
        a0, _ = self._terms(x, u, self.z)
        z1 = self._advance(x, u) if self.z.shape[-1] else self.z
        k0 = self._kin(x)
        v0 = quat_rotate(x[..., 6:10], a0[..., :3])
        x1 = self._apply(xn, v0 * h, a0[..., 3:6], k0)
        a1, _ = self._terms(x1, u, z1)
        th = self.model.theta.to(x)
        a1 = a1 + crude_accel(x1, u, th) - crude_accel(xn, u, th)
        v1 = quat_rotate(x1[..., 6:10], a1[..., :3])
        self.z = z1
        return self._apply(xn, 0.5 * (v0 + v1) * h, 0.5 * (a0[..., 3:6] + a1[..., 3:6]), 0.5 * (k0 + self._kin(x1)))

    def _advance(self, x: Tensor, u: Tensor) -> Tensor:
        """Hidden states one step on, exact under the hold of their inputs (clocks tick)."""
        from scipy.linalg import expm

        m, h = self.model, self.dt
        parts = []
        xa, ur = m.compose(x, u, self.z)
        for e in m._dynamic_terms():
            term, eta = e["term"], e["eta"]
            if not term.hidden and not e["adaptive"]:
                continue
            z = m.hidden_of(e, self.z)
            if e["adaptive"]:  # estimated coefficients: constant over a prediction
                parts.append(z)
                continue
            if term.clock:
                parts.append(z + h)
                continue
            A, B = (t.double().numpy() for t in term.hidden_ss(eta, z))
            nh, nv = B.shape
            aug = np.zeros((nh + nv, nh + nv))
            aug[:nh, :nh], aug[:nh, nh:] = A, B
            E = torch.as_tensor(expm(aug * h), dtype=z.dtype)
            own = m._own_inputs(e)
            v = term.source(x if own else xa, u if own else ur, m.consts).to(z)
            parts.append(z @ E[:nh, :nh].T + v @ E[:nh, nh:].T)
        return torch.cat(parts, -1)


def write_augmented_env(path: str | Path, env_spec: dict, model: AugmentedModel) -> Path:
    """Save the augmented simulation (module docstring) as JSON."""
    spec = {"id": env_spec["id"], "entry_point": env_spec.get("entry_point"), "kwargs": dict(env_spec.get("kwargs") or {})}
    if not spec["entry_point"] and spec["id"] in gym.registry:
        ep = gym.spec(spec["id"]).entry_point
        spec["entry_point"] = ep if isinstance(ep, str) else None
    p = Path(path)
    p.write_text(json.dumps({"kind": ENV_KIND, "version": 1, "env": spec, "model": model.to_dict()}, indent=2, default=float))
    return p


def _load(spec) -> dict:
    if isinstance(spec, (str, Path)):
        p = Path(spec).expanduser()
        if not p.exists():
            raise FileNotFoundError(f"augmented env spec {p} does not exist (diagnose.py model.source=env writes augmented_env.json)")
        try:
            spec = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(spec, dict) or spec.get("kind") != ENV_KIND:
        raise ValueError(f"expected an augmented env spec (kind={ENV_KIND!r}, diagnose.py's augmented_env.json)")
    return spec


class AugmentedEnv(gym.Env):
    """The inner env of ``spec`` (path or dict, module docstring) plus the terms.

    Args:
        spec: ``augmented_env.json`` (path) or its dict.
        max_episode_steps: truncation horizon (default none).
        **inner_kwargs: override the inner env's kwargs.
    """

    metadata = {"render_modes": []}

    def __init__(self, spec, max_episode_steps: int | None = None, **inner_kwargs: Any):
        from .replay import make_env

        d = _load(spec)
        env_spec = dict(d["env"])
        env_spec["kwargs"] = {**dict(env_spec.get("kwargs") or {}), **inner_kwargs}
        self.inner = make_env(env_spec)
        self.dt = float(getattr(self.inner, "dt"))
        self.model = AugmentedModel.from_dict(d["model"])
        self.correction = TermCorrection(self.model, self.dt)
        self.observation_space = self.inner.observation_space
        self.action_space = self.inner.action_space
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self._x: Tensor | None = None
        self._started = False
        self._steps = 0

    def _true(self, obs, info) -> Tensor:
        t = info.get("true_state") if isinstance(info, dict) else None
        return torch.as_tensor(np.asarray(obs if t is None else t, dtype=np.float64)[:STATE_DIM])

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        obs, info = self.inner.reset(seed=seed, options=options)
        self._x = self._true(obs, info)
        self._noise = torch.as_tensor(np.asarray(obs, dtype=np.float64)[:STATE_DIM]) - self._x
        self._started = False
        self._steps = 0
        info = dict(info)
        info["true_state"] = self._x.numpy().copy()
        return obs, info

    def step(self, action):
        if self._x is None:
            raise RuntimeError("call reset() before step()")
        u = torch.as_tensor(np.clip(np.asarray(action, dtype=np.float64).reshape(4), -1, 1))[None]
        if not self._started:
            self.correction.begin(self._x[None], u)
            self._started = True
        self.inner.reset(options={"state": self._x.numpy()})
        obs, reward, terminated, truncated, info = self.inner.step(np.asarray(action, dtype=np.float32))
        xn = self._true(obs, info)
        noise = torch.as_tensor(np.asarray(obs, dtype=np.float64)[:STATE_DIM]) - xn
        x1 = self.correction.step(self._x[None], u, xn[None])[0]
        if not bool(torch.isfinite(x1).all()):
            terminated, x1 = True, xn
        self._x = x1
        self._steps += 1
        out = x1 + noise  # the inner env's measurement error carried over
        out = torch.cat((out[:6], quat_normalize(out[6:10]), out[10:13]))
        info = dict(info)
        info["true_state"] = x1.numpy().copy()
        if self.max_episode_steps is not None and self._steps >= self.max_episode_steps:
            truncated = True
        return out.numpy().astype(np.float32), reward, bool(terminated), bool(truncated), info


def register_augmented_env(env_id: str) -> None:
    """Register :class:`AugmentedEnv` under ``env_id`` (idempotent)."""
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point="heli_torch.discrepancy.augmented_env:AugmentedEnv")
