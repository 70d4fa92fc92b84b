"""The maneuver table and its parts: :class:`Maneuver` (a reference indexed by nominal
time, with the prior knowledge trajectory learning may use), :class:`Reference` (its
value at given times) and :class:`Plane`. Built by :mod:`.program`, named in
:mod:`.maneuvers` (see there for what the table holds)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor

from ..geometry import quat_normalize
from ..state import GRAVITY

__all__ = ["Maneuver", "Reference", "Plane", "NOMINAL_DRAG"]

_DT = 0.01  # s, table step of nominal time
_SMOOTH = 0.08  # s, Gaussian smoothing of the velocity
_BLEND = 0.3  # s, flat <-> prescribed attitude blend at the ends of an aerobatic run
# Nominal body-frame drag (1/s) of the crude model (A_x, A_y, A_z); the flat attitude
# leans against it.
NOMINAL_DRAG = (-0.18, -0.43, -0.49)
# Thrust boost of in-place rotations (upright, inverted): k_up + k_inv = 4 balances
# gravity on average over a steady rotation; inverted thrust is kept small because
# cyclic authority fades with negative thrust (hub moment ~ K_beta + T h).
K_UP, K_INV = 2.7, 1.3
THRUST_MIN, THRUST_MAX = -15.0, 30.0  # m/s^2, bounds of designed thrust
_G = torch.tensor([0.0, 0.0, GRAVITY], dtype=torch.float64)
_UP = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
_EZ = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)



class Reference(NamedTuple):
    """The maneuver sampled at nominal times ``s (*B,)``; every field ``(*B, k)``."""

    pos: Tensor  # (*B, 3) m NED
    vel: Tensor  # (*B, 3) m/s
    acc: Tensor  # (*B, 3) m/s^2
    quat: Tensor  # (*B, 4) body -> NED
    rate: Tensor  # (*B, 3) rad/s body
    ang_acc: Tensor  # (*B, 3) rad/s^2 body
    thrust: Tensor  # (*B,) m/s^2 signed specific thrust along the body up axis
    engine_on: Tensor  # (*B,) bool
    autorotation: Tensor  # (*B,) bool
    landing: Tensor  # (*B,) bool


@dataclass(frozen=True)
class Plane:
    """Prior knowledge that positions in ``[s0, s1]`` satisfy ``normal . p = offset``."""

    s0: float
    s1: float
    normal: tuple[float, float, float]
    offset: float


@dataclass(frozen=True, eq=False)
class Maneuver:
    """A tabulated maneuver program; see the module docstring. Tensors are float64
    with ``K`` rows at nominal times ``s_k = k dt``."""

    name: str
    dt: float
    pos: Tensor  # (K, 3)
    vel: Tensor  # (K, 3)
    acc: Tensor  # (K, 3)
    quat: Tensor  # (K, 4)
    rate: Tensor  # (K, 3)
    ang_acc: Tensor  # (K, 3)
    thrust: Tensor  # (K,)
    engine_on: Tensor  # (K,) bool
    autorotation: Tensor  # (K,) bool
    landing: Tensor  # (K,) bool
    segments: tuple[tuple[str, float, float], ...] = ()
    stay_in_place: tuple[tuple[float, float], ...] = ()
    planes: tuple[Plane, ...] = ()
    description: str = ""
    _cache: dict = field(default_factory=dict, repr=False)

    @property
    def duration(self) -> float:
        """Nominal duration (s)."""
        return (self.pos.shape[0] - 1) * self.dt

    @property
    def times(self) -> Tensor:
        """Nominal times of the table rows ``(K,)`` s."""
        return torch.arange(self.pos.shape[0], dtype=torch.float64) * self.dt

    def initial_state(self, dtype: torch.dtype = torch.float64, device=None) -> Tensor:
        """The reference state ``(13,)`` at ``s = 0`` (a trim hover or forward flight)."""
        x = torch.cat((self.pos[0], self.vel[0], self.quat[0], self.rate[0]))
        return x.to(dtype=dtype, device=device)

    def _tables(self, dtype: torch.dtype, device) -> dict[str, Tensor]:
        key = (dtype, str(device))
        if key not in self._cache:
            names = ("pos", "vel", "acc", "quat", "rate", "ang_acc", "thrust")
            t = {k: getattr(self, k).to(dtype=dtype, device=device) for k in names}
            t["engine_on"] = self.engine_on.to(device=device)
            t["autorotation"] = self.autorotation.to(device=device)
            t["landing"] = self.landing.to(device=device)
            self._cache[key] = t
        return self._cache[key]

    def at(self, s: Tensor | float) -> Reference:
        """Sample at nominal times ``s (*B,)`` s (clamped to ``[0, duration]``):
        linear interpolation, normalised linear interpolation for the quaternion,
        flags from the earlier row."""
        s = torch.as_tensor(s)
        if not s.is_floating_point():
            s = s.to(torch.float64)
        t = self._tables(s.dtype, s.device)
        K = self.pos.shape[0]
        x = (s / self.dt).clamp(0.0, K - 1.0)
        i0 = x.floor().long().clamp(max=K - 2)
        w = (x - i0.to(x.dtype))[..., None]

        def vec(name):
            a, b = t[name][i0], t[name][i0 + 1]
            return a + w * (b - a)

        thrust = t["thrust"][i0] + w[..., 0] * (t["thrust"][i0 + 1] - t["thrust"][i0])
        return Reference(
            pos=vec("pos"),
            vel=vec("vel"),
            acc=vec("acc"),
            quat=quat_normalize(vec("quat")),
            rate=vec("rate"),
            ang_acc=vec("ang_acc"),
            thrust=thrust,
            engine_on=t["engine_on"][i0],
            autorotation=t["autorotation"][i0],
            landing=t["landing"][i0],
        )

    def in_place_mask(self, s: Tensor) -> Tensor:
        """``(*B,)`` bool: nominal times ``s`` inside a ``stay_in_place`` window."""
        m = torch.zeros_like(s, dtype=torch.bool)
        for s0, s1 in self.stay_in_place:
            m |= (s >= s0) & (s <= s1)
        return m

    def metadata(self) -> dict:
        """JSON-able description: duration, segments, prior knowledge windows."""
        return {
            "name": self.name,
            "description": self.description,
            "duration_s": self.duration,
            "table_dt_s": self.dt,
            "segments": [{"name": n, "s0": a, "s1": b} for n, a, b in self.segments],
            "stay_in_place": [{"s0": a, "s1": b} for a, b in self.stay_in_place],
            "planes": [
                {"s0": p.s0, "s1": p.s1, "normal": list(p.normal), "offset": p.offset} for p in self.planes
            ],
            "engine_off_s": [float(v) for v in self.times[~self.engine_on][:1]],
        }

