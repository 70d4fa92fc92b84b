r"""Replay recordings in a simulator: any gymnasium env of the project's conventions.

The simulation to diagnose can be a simulator rather than a crude model: the env is
started at recorded states and fed the recorded actions, and what it predicts is
compared with what the recording shows next. The conventions (those of
``HeliTorch-v0``): the observation is the 13-D state of :mod:`heli_torch.state`, the
action the 4 controls in [-1, 1] held for the env's ``dt`` seconds, and
``reset(options={"state": x})`` starts the env at ``x`` (its internal states, if it
has any, in whatever equilibrium it chooses). Only the gymnasium API is used; nothing
here knows which simulator it is.

For a recording at ``dt_rec = n dt_env`` (``n`` a whole number) one recorded frame is
``n`` env steps with its action held. With the recorded frames ``x_t`` and actions
``u_t``::

    one step:    x^_{t+1} = env(reset x_t; step u_t)              (every interval)
    multi-step:  x^_{t+H} = env(reset x_t; step u_t .. u_{t+H-1})   (held-out fit)

and the simulator's interval-average prediction for the design
(:func:`replay_interval_accel`, rows of :mod:`.design`)::

    y^_t = ((v^_{t+1} - v_t) / h - g e_down,  (w^_{t+1} - w_t) / h)

so that ``y_t - y^_t = (v_{t+1} - v^_{t+1}) / h, ...`` is the simulator's own residual.

Speed: an env whose gymnasium spec has a ``vector_entry_point`` (``HeliTorch-v0`` has,
:class:`heli_torch.sim.vector_env.HeliVectorEnv`) is replayed in batches, one vector
env of ``batch`` copies started at ``batch`` recorded states at once (``reset(options=
{"state": (B, 13)})``, the vector form of the convention); any other env one start at a
time (about 20 ms per reset and step for ``HeliTorch-v0``, measured: a few minutes for
an hour of recordings).
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import torch
from torch import Tensor

from ..state import GRAVITY, STATE_DIM

__all__ = ["EnvReplay", "make_env", "replay_interval_accel", "EnvError", "EnvPredictor"]


class EnvError(ValueError):
    """The env does not follow the conventions the replay needs (one line, naming what)."""


def _register(spec: dict) -> str:
    import gymnasium as gym

    env_id = spec.get("id")
    if not env_id:
        raise EnvError("env.id is missing (a gymnasium id, e.g. HeliTorch-v0)")
    if spec.get("entry_point") and env_id not in gym.registry:
        gym.register(id=env_id, entry_point=spec["entry_point"], vector_entry_point=spec.get("vector_entry_point"))
    if env_id not in gym.registry:
        raise EnvError(f"env.id {env_id!r} is not registered; give env.entry_point=MODULE:CLASS")
    return env_id


def make_env(spec: dict, num_envs: int | None = None):
    """The env of ``spec = {"id", "entry_point" (optional "module:Class", registered on
    the fly, with ``vector_entry_point`` if given), "kwargs"}``, unwrapped; with
    ``num_envs`` its vector form when the spec has a ``vector_entry_point`` (else the
    single env)."""
    import gymnasium as gym

    env_id = _register(spec)
    kw = dict(spec.get("kwargs") or {})
    try:
        if num_envs and gym.spec(env_id).vector_entry_point is not None:
            return gym.make_vec(env_id, num_envs=int(num_envs), vectorization_mode="vector_entry_point", **kw)
        return gym.make(env_id, **kw).unwrapped
    except TypeError as e:
        raise EnvError(f"env {env_id!r} could not be made with kwargs {sorted(kw)}: {e}") from None


def _obs(o) -> np.ndarray:
    return np.asarray(o, dtype=np.float64)


class EnvReplay:
    """Replays recordings in ``env`` (a gymnasium env or vector env, or a spec dict for
    :func:`make_env`); checks the conventions first (:class:`EnvError` naming what is
    missing).

    Args:
        env: the env, or ``{"id", "entry_point", "kwargs"}``.
        batch: starts replayed at once in a vector env.
    """

    def __init__(self, env, batch: int = 1024):
        import gymnasium as gym

        self.spec = dict(env) if isinstance(env, dict) else None
        self.name = (self.spec or {}).get("id") or type(getattr(env, "unwrapped", env)).__name__
        self.batch = int(batch)
        if self.spec is not None:
            env = make_env(self.spec, num_envs=self.batch)
        self.vector = isinstance(env, gym.vector.VectorEnv)
        self.env = env if self.vector else getattr(env, "unwrapped", env)
        self.n_envs = int(env.num_envs) if self.vector else 1
        self.dt = self._check()
        self.deterministic: bool | None = None

    # ---- conventions ---------------------------------------------------------------
    def _check(self) -> float:
        e = self.env
        dt = getattr(e, "dt", None)
        if dt is None:
            raise EnvError(f"env {self.name}: has no attribute dt (its step period in s); the replay needs it")
        try:
            dt = float(dt)
        except (TypeError, ValueError):
            raise EnvError(f"env {self.name}: dt must be a number of seconds, got {dt!r}") from None
        if not dt > 0:
            raise EnvError(f"env {self.name}: dt must be > 0 s, got {dt}")
        try:
            params = inspect.signature(e.reset).parameters
        except (TypeError, ValueError):
            params = {}
        if "options" not in params and not any(p.kind == p.VAR_KEYWORD for p in params.values()):
            raise EnvError(f"env {self.name}: reset() takes no options; the replay needs reset(options={{'state': x}})")
        x0 = np.zeros((self.n_envs, STATE_DIM)) if self.vector else np.zeros(STATE_DIM)
        x0[..., 2], x0[..., 6] = -20.0, 1.0
        try:
            obs, _ = e.reset(seed=0, options={"state": x0})
        except Exception as err:  # noqa: BLE001  (whatever the env raises: report it in one line)
            raise EnvError(f"env {self.name}: reset(options={{'state': x}}) failed: {type(err).__name__}: {err}") from None
        o = _obs(obs).reshape(-1)[:STATE_DIM] if not self.vector else _obs(obs)[0]
        if o.shape[0] < STATE_DIM or abs(o[2] + 20.0) > 1.0 or abs(abs(o[6]) - 1.0) > 0.05:
            raise EnvError(f"env {self.name}: reset(options={{'state': x}}) did not start at x (a 13-D state of heli_torch.state); "
                           f"observation {np.round(o[:STATE_DIM], 3).tolist()}")  # fmt: skip
        return dt

    def _steps_per_frame(self, dt_rec: float) -> int:
        n = dt_rec / self.dt
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise EnvError(f"env {self.name}: the recordings' frame period {dt_rec} s is not a whole number of the env's dt {self.dt} s")
        return int(round(n))

    # ---- replay --------------------------------------------------------------------
    def predict(self, x0: Tensor, u: Tensor, dt_rec: float, correct=None, hidden0: Tensor | None = None) -> Tensor:
        """States after each recorded frame ``(B, H+1, 13)`` from ``x0 (B, 13)`` under
        ``u (B, H, 4)``; frame 0 is the observation after the reset. ``correct`` (optional,
        :class:`.augmented_env.TermCorrection`): ``correct.begin(x0, u_0, hidden0)`` per
        batch, then ``x_next = correct.step(x, u, x_next)`` after every frame, the env
        restarted at its result (the augmented simulation)."""
        n = self._steps_per_frame(dt_rec)
        B, H = u.shape[0], u.shape[1]
        out = torch.empty(B, H + 1, STATE_DIM, dtype=torch.float64)
        chunk = self.n_envs if self.vector else 1
        for s in range(0, B, chunk):
            xs, us = x0[s : s + chunk].double(), u[s : s + chunk].double()
            m = xs.shape[0]
            if correct is not None:
                correct.begin(xs, us[:, 0], None if hidden0 is None else hidden0[s : s + m])
            out[s : s + m] = self._predict_chunk(xs, us, n, correct)
        return out

    def _reset(self, x: Tensor) -> Tensor:
        if self.vector:
            X = np.zeros((self.n_envs, STATE_DIM))
            X[:, 6] = 1.0
            X[:, 2] = -20.0
            X[: x.shape[0]] = x.numpy()
            obs, _ = self.env.reset(options={"state": X})
            return torch.as_tensor(_obs(obs)[: x.shape[0], :STATE_DIM])
        obs, _ = self.env.reset(options={"state": x[0].numpy()})
        return torch.as_tensor(_obs(obs)[:STATE_DIM])[None]

    def _step(self, u: Tensor, m: int) -> Tensor:
        if self.vector:
            U = np.zeros((self.n_envs, 4), dtype=np.float32)
            U[:m] = u.numpy()
            obs = self.env.step(U)[0]
            return torch.as_tensor(_obs(obs)[:m, :STATE_DIM])
        obs = self.env.step(u[0].numpy().astype(np.float32))[0]
        return torch.as_tensor(_obs(obs)[:STATE_DIM])[None]

    def _predict_chunk(self, x0: Tensor, u: Tensor, n: int, correct) -> Tensor:
        m, H = u.shape[:2]
        xs = [self._reset(x0)]
        x = xs[0]
        for k in range(H):
            for _ in range(n):
                xn = self._step(u[:, k], m)
            if correct is not None:
                xn = correct.step(x, u[:, k], xn)
                if k + 1 < H:
                    self._reset(xn)
            xs.append(xn)
            x = xn
        return torch.stack(xs, 1)

    def one_step(self, states: Tensor, actions: Tensor, dt_rec: float, lengths: Tensor | None = None) -> Tensor:
        """The simulator's next state for every recorded interval ``(K, N-1, 13)`` (NaN past
        an episode's end); also sets :attr:`deterministic` (the same start replayed twice
        gives the same prediction, to 1e-6)."""
        K, N = states.shape[:2]
        L = torch.full((K,), N) if lengths is None else torch.as_tensor(lengths)
        ep, t = [], []
        for k in range(K):
            ep.append(torch.full((int(L[k]) - 1,), k))
            t.append(torch.arange(int(L[k]) - 1))
        ep, t = torch.cat(ep), torch.cat(t)
        x0 = states[ep, t, :STATE_DIM].double()
        u = actions[ep, t].double()[:, None]
        dup = min(4, x0.shape[0])
        pred = self.predict(torch.cat((x0, x0[:dup])), torch.cat((u, u[:dup])), dt_rec)[:, 1]
        self.deterministic = bool((pred[-dup:] - pred[:dup]).abs().max() < 1e-6)
        out = torch.full((K, N - 1, STATE_DIM), float("nan"), dtype=torch.float64)
        out[ep, t] = pred[: ep.numel()]
        return out


def replay_interval_accel(replay: EnvReplay, states: Tensor, actions: Tensor, dt: float, lengths: Tensor | None = None) -> Tensor:
    """The simulator's interval-average prediction ``(K, N-1, 6)`` in the design's rows
    (module docstring); NaN past an episode's end."""
    x = states[..., :STATE_DIM].double()
    nxt = replay.one_step(x, actions, dt, lengths)
    g = x.new_tensor([0.0, 0.0, GRAVITY])
    return torch.cat(((nxt[..., 3:6] - x[:, :-1, 3:6]) / dt - g, (nxt[..., 10:13] - x[:, :-1, 10:13]) / dt), -1)


class EnvPredictor:
    """A simulator as a predictor of recordings (what :func:`.evaluate.rollout_errors`
    rolls out): ``predict(x0 (B, 13), u (B, H, 4), dt, hidden0) -> (B, H+1, 13)``; with
    ``model`` (an :class:`~.augmented.AugmentedModel`) the simulator plus its terms
    (:class:`.augmented_env.TermCorrection`), restarted at the corrected state every
    frame."""

    def __init__(self, replay: EnvReplay, model=None):
        self.replay, self.model = replay, model

    @property
    def hidden_dim(self) -> int:
        return 0 if self.model is None else self.model.hidden_dim

    def hidden_from_recording(self, states, actions, dt, lengths=None):
        if self.model is None:
            return actions.new_zeros(*actions.shape[:-1], 0)
        return self.model.hidden_from_recording(states, actions, dt, lengths)

    def correct_actions(self, actions, dt, lengths=None):
        return actions if self.model is None else self.model.correct_actions(actions, dt, lengths)

    def predict(self, x0: Tensor, u: Tensor, dt: float, hidden0: Tensor | None = None) -> Tensor:
        if self.model is None:
            return self.replay.predict(x0[..., :STATE_DIM], u, dt)
        from .augmented_env import TermCorrection

        return self.replay.predict(x0[..., :STATE_DIM], u, dt, TermCorrection(self.model, dt), hidden0)


_ = math
