"""Pilots: feedback controllers that fly a :class:`~.maneuvers.Maneuver` from *measured*
states, like a human at the sticks (they never read the simulator's truth).

The control law (:func:`pilot_action`), batched over demos ``(B,)``, cascaded:

1. translation: ``a_des = a_ref + sat(K_p e_p + K_v e_v + K_i int e_p)``, with
   ``e_p = p_ref + delta_t - p`` (``delta_t``: the pilot's slow setpoint drift, the
   paper's demonstration drift) and ``e_v = v_ref - v``;
2. rotor force needed per unit mass ``f = a_des - g e_down - R(q) a_drag(v_body)``
   (the crude model's drag ``A v`` and tail side force ``D_0``: the pilot's experience),
   and the reference's own ``f_ref`` (without ``D_0``);
3. desired attitude ``q_des = exp(phi_c) * q_ref``: the reference attitude tilted by
   the rotation ``phi_c`` (NED, bounded by ``max_tilt``) that takes ``f_ref`` to ``f``.
   Upright or inverted, this points the rotor axis so that its signed thrust gives
   ``f``: no special case for inverted flight;
4. signed thrust along the current body up axis ``n = -z_b``:
   ``T = T_ref + n . (f - f_ref)`` (``T_ref``: the maneuver's thrust feedforward,
   negative when inverted), bounded, collective ``u_4 = (-T/s - D_4) / C_4`` with
   ``s = (Omega/Omega_0)^2``. In an autorotation glide the collective governs rotor
   speed instead, ``u_4 = u_4^auto + k_Omega (Omega/Omega_0 - 0.9)``, and below the
   flare height the landing flies by height: ground speed fading with height,
   sink rate ``0.3 + k_h h``, level reference attitude;
5. attitude: ``e_R = log(q^-1 q_des)`` (body), ``w_cmd = R_e w_ref + K_R e_R``,
   ``alpha = R_e alpha_ref + K_w (w_cmd - w)``, and the cyclic/pedal from inverting
   the crude model ``pdot = B_x p + C_1 u_1 s + D_1 + E_x q r`` (and q, r) with the
   damping offset at the commanded rate ``p_cmd`` (the helicopter's own damping stays
   in the loop) and, a deviation from the crude model, the cyclic authority the pilot
   feels growing with thrust, ``(K + T) / (K + g)``.

:class:`PerfectPilot` flies at nominal timing with tuned gains. :class:`HumanPilot`
(one per demo, its own seed) draws a smooth monotone time warp ``s = w(t)``, a
reaction delay (feedback from a delayed, partly extrapolated measurement), gain
multipliers, colored stick noise and a slow wander of its position setpoint. Both
return a :class:`PilotPlan`: those draws on the frame grid, which :class:`PilotBatch`
stacks to fly ``B`` demos in one batched simulator.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from ..dynamics.crude import DEFAULT_PARAMS, NOMINAL_ROTOR_SPEED
from ..geometry import quat_conj, quat_exp, quat_log, quat_mul, quat_rotate, quat_rotate_inv
from ..state import GRAVITY, POS, QUAT, RATE, VEL
from .maneuvers import Maneuver, Reference

__all__ = ["PilotGains", "PilotPlan", "PerfectPilot", "HumanPilot", "PilotBatch", "LawState", "pilot_action"]


@dataclass(frozen=True)
class PilotGains:
    """Feedback gains and bounds of :func:`pilot_action` (SI units)."""

    pos: float = 1.2  # K_p, 1/s^2
    vel: float = 2.0  # K_v, 1/s
    integral: float = 0.6  # K_i, 1/s^3
    att: float = 5.0  # K_R roll/pitch, 1/s
    att_yaw: float = 6.0  # K_R yaw, 1/s
    rate: float = 10.0  # K_w roll/pitch, 1/s
    rate_yaw: float = 14.0  # K_w yaw, 1/s
    max_acc: float = 8.0  # m/s^2, bound of the translational feedback
    max_tilt: float = 0.6  # rad, bound of the force-direction correction phi_c
    thrust_min: float = -16.0  # m/s^2 (cyclic authority fades under strong negative thrust)
    thrust_max: float = 35.0  # m/s^2
    authority: float = 32.0  # m/s^2, K: cyclic authority felt ~ (K + T) / (K + g)
    rotor: float = 1.0  # k_Omega, collective per relative rotor-speed error (autorotation)
    auto_collective: float = 0.05  # collective of a steady autorotation at Omega_0
    flare_height: float = 7.0  # m, an autorotation's flare starts below it
    sink_slope: float = 1.2  # 1/s, landing sink rate per metre of height

    def as_tensor(self, dtype=torch.float64, device=None) -> Tensor:
        return torch.tensor([float(v) for v in asdict(self).values()], dtype=dtype, device=device)

    @staticmethod
    def names() -> tuple[str, ...]:
        return tuple(asdict(PilotGains()).keys())


_GI = {k: i for i, k in enumerate(PilotGains.names())}

# The pilot's model of the machine: the crude model's nominal numbers (its experience).
PILOT_MODEL: dict[str, float] = dict(DEFAULT_PARAMS)


class LawState(NamedTuple):
    """Memory of :func:`pilot_action`: ``integral (B, 3)`` of the position error (m s),
    ``touched (B,)`` bool, an autorotation has touched down."""

    integral: Tensor
    touched: Tensor

    @staticmethod
    def zeros(batch: int, dtype=torch.float64, device=None) -> "LawState":
        return LawState(torch.zeros(batch, 3, dtype=dtype, device=device), torch.zeros(batch, dtype=torch.bool, device=device))


@dataclass
class PilotPlan:
    """One demo's pilot, realised on the frame grid ``t_j = j / fps`` (``N`` frames).

    Attributes:
        s: ``(N,)`` nominal maneuver time flown at each frame (the true time warp), s.
        s_dot, s_ddot: ``(N,)`` its first and second time derivatives (1, 1/s).
        length: frames of the demo (``s`` reaches the maneuver's end at ``length - 1``).
        delay: reaction delay in frames; ``anticipation`` the fraction of it the pilot
            extrapolates the delayed measurement over.
        gains: ``(G,)`` feedback gains (:class:`PilotGains` order).
        noise: ``(N, 4)`` stick noise added to the controls.
        drift: ``(N, 3)`` setpoint drift ``delta_t`` (m, NED).
        params: JSON-able summary (the draws), for the ground-truth sidecar.
    """

    s: Tensor
    s_dot: Tensor
    s_ddot: Tensor
    length: int
    delay: int
    anticipation: float
    gains: Tensor
    noise: Tensor
    drift: Tensor
    params: dict = field(default_factory=dict)


def _nominal_frames(maneuver: Maneuver, fps: float) -> int:
    return int(math.floor(maneuver.duration * fps + 1e-9)) + 1


class PerfectPilot:
    """Nominal timing (``s = t``), no delay, no noise, no drift, gains ``gains``."""

    def __init__(self, gains: PilotGains | None = None):
        self.gains = gains or PilotGains()

    def plan(self, maneuver: Maneuver, fps: float, n_frames: int | None = None) -> PilotPlan:
        """The plan on ``n_frames`` frames (default: the maneuver's nominal length)."""
        L = _nominal_frames(maneuver, fps)
        N = max(L, n_frames or 0)
        t = torch.arange(N, dtype=torch.float64) / fps
        return PilotPlan(
            s=t.clamp(max=maneuver.duration),
            s_dot=(t <= maneuver.duration).to(torch.float64),
            s_ddot=torch.zeros(N, dtype=torch.float64),
            length=L,
            delay=0,
            anticipation=0.0,
            gains=self.gains.as_tensor(),
            noise=torch.zeros(N, 4, dtype=torch.float64),
            drift=torch.zeros(N, 3, dtype=torch.float64),
            params={"kind": "perfect", "gains": asdict(self.gains)},
        )

    def __repr__(self) -> str:
        return f"PerfectPilot({self.gains})"


def _ou(gen: torch.Generator, n: int, k: int, std: Tensor | float, tau: float, dt: float) -> Tensor:
    """Stationary Ornstein-Uhlenbeck / AR(1) samples ``(n, k)``: ``x_{j+1} = a x_j +
    sqrt(1 - a^2) std xi_j``, ``a = exp(-dt / tau)``."""
    a = math.exp(-dt / tau)
    xi = torch.randn(n, k, generator=gen, dtype=torch.float64)
    out = torch.empty(n, k, dtype=torch.float64)
    x = xi[0]
    b = math.sqrt(1 - a * a)
    for j in range(n):  # n ~ thousands, cheap
        out[j] = x
        if j + 1 < n:
            x = a * x + b * xi[j + 1]
    return out * torch.as_tensor(std, dtype=torch.float64)


class HumanPilot:
    """A human-like pilot, suboptimal in its own way per demo (all draws from
    ``torch.Generator().manual_seed(seed)``).

    Args:
        seed: this demo's seed.
        tempo_spread: std of the overall tempo (log-rate; clipped to +-2 std): the demo
            lasts ``duration / tempo`` give or take (0.07: +-15 % at the extremes, about
            +-20 % with the local variation).
        local_tempo: amplitude of the smooth within-maneuver rate variation (log-rate,
            three random sinusoids with periods drawn in ``tempo_periods``).
        tempo_periods: range (s) of those periods. Slow variations (periods of the
            maneuver's length) move the demo far from a linear stretch of nominal time
            (a sinusoid of amplitude a and period P shifts it by up to ~a P / pi).
        delay: range (s) of the reaction delay.
        anticipation: range of the fraction of the delay the pilot extrapolates over.
        skill: translational gains relative to the perfect pilot's.
        gain_spread: std of the log of per-demo gain multipliers.
        stick_noise: std of the colored stick noise per control, correlation ``noise_tau`` s.
        drift: typical setpoint wander (m) reached by the end of the maneuver
            (horizontal; a third of it vertically), an integrated OU velocity.
        drift_rate: the wander's random-walk intensity instead (m/sqrt(s), horizontal;
            a third of it vertically), whatever the maneuver's length: the integrated
            OU velocity of std ``drift_rate / sqrt(2 drift_tau)`` has
            ``Var delta(t) -> drift_rate^2 t`` for ``t >> drift_tau``. None: ``drift``.
        base_gains: the gains the multipliers apply to.
    """

    def __init__(
        self,
        seed: int,
        tempo_spread: float = 0.07,
        local_tempo: float = 0.05,
        tempo_periods: tuple[float, float] = (2.0, 8.0),
        delay: tuple[float, float] = (0.1, 0.2),
        anticipation: tuple[float, float] = (0.3, 0.7),
        skill: float = 0.6,
        gain_spread: float = 0.2,
        stick_noise: tuple[float, float, float, float] = (0.03, 0.03, 0.03, 0.015),
        noise_tau: float = 0.3,
        drift: float = 1.3,
        drift_tau: float = 2.0,
        drift_rate: float | None = None,
        base_gains: PilotGains | None = None,
    ):
        if delay[0] < 0 or delay[1] < delay[0]:
            raise ValueError(f"delay must be a range (lo, hi) with 0 <= lo <= hi, got {delay}")
        self.seed = int(seed)
        self.tempo_spread, self.local_tempo = float(tempo_spread), float(local_tempo)
        if not 0 < tempo_periods[0] <= tempo_periods[1]:
            raise ValueError(f"tempo_periods must be a range (lo, hi) with 0 < lo <= hi (s), got {tempo_periods}")
        self.tempo_periods = (float(tempo_periods[0]), float(tempo_periods[1]))
        self.delay, self.anticipation = tuple(delay), tuple(anticipation)
        self.skill, self.gain_spread = float(skill), float(gain_spread)
        self.stick_noise, self.noise_tau = tuple(stick_noise), float(noise_tau)
        self.drift, self.drift_tau = float(drift), float(drift_tau)
        if drift_rate is not None and not drift_rate >= 0:
            raise ValueError(f"drift_rate must be >= 0 (m/sqrt(s)) or None, got {drift_rate}")
        self.drift_rate = None if drift_rate is None else float(drift_rate)
        self.base_gains = base_gains or PilotGains()

    def __repr__(self) -> str:
        return f"HumanPilot(seed={self.seed})"

    def plan(self, maneuver: Maneuver, fps: float, n_frames: int | None = None) -> PilotPlan:
        """Draw this demo's imperfections on at least ``n_frames`` frames (more if the
        demo is slower than nominal)."""
        gen = torch.Generator().manual_seed(self.seed)
        dt = 1.0 / fps
        D = maneuver.duration
        u = lambda: float(torch.rand((), generator=gen, dtype=torch.float64))  # noqa: E731
        # tempo: log-rate = overall + sum of 3 sinusoids -> s(t) = int_0^t rate
        z = float(torch.randn((), generator=gen, dtype=torch.float64).clamp(-2, 2))
        tempo = math.exp(self.tempo_spread * z)
        lo, hi = self.tempo_periods
        periods = [lo + (hi - lo) * u() for _ in range(3)]
        phases = [2 * math.pi * u() for _ in range(3)]
        amps = [self.local_tempo * (0.5 + u()) / 1.5 for _ in range(3)]
        n_grid = int(math.ceil(D / (tempo * math.exp(-sum(amps))) * fps)) + 2
        N = max(n_grid, n_frames or 0)
        t = torch.arange(N, dtype=torch.float64) * dt
        lr = sum(a * torch.sin(2 * math.pi * t / P + ph) for a, P, ph in zip(amps, periods, phases))
        dlr = sum(a * 2 * math.pi / P * torch.cos(2 * math.pi * t / P + ph) for a, P, ph in zip(amps, periods, phases))
        rate = tempo * torch.exp(lr - lr[0])  # start at the overall tempo
        rate_dot = rate * dlr
        s = torch.cat((rate.new_zeros(1), torch.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt, 0)))
        done = s >= D
        length = int(torch.nonzero(done)[0]) + 1 if bool(done.any()) else N
        after = torch.arange(N) >= length
        s = s.clamp(max=D)
        s_dot = torch.where(after, torch.zeros_like(rate), rate)
        s_ddot = torch.where(after, torch.zeros_like(rate), rate_dot)
        # reaction delay, anticipation, gains
        delay_s = self.delay[0] + (self.delay[1] - self.delay[0]) * u()
        delay = int(round(delay_s * fps))
        antic = self.anticipation[0] + (self.anticipation[1] - self.anticipation[0]) * u()
        g = self.base_gains.as_tensor()
        for k in ("pos", "vel", "integral"):
            g[_GI[k]] *= self.skill
        mult = torch.exp(self.gain_spread * torch.randn(len(g), generator=gen, dtype=torch.float64))
        for k in ("max_acc", "max_tilt", "thrust_min", "thrust_max", "authority", "auto_collective"):
            mult[_GI[k]] = 1.0
        g = g * mult
        noise = _ou(gen, N, 4, torch.tensor(self.stick_noise), self.noise_tau, dt)
        # drift: integrated OU velocity, sized to reach ~drift m by the end
        if self.drift_rate is None:
            sig_v = self.drift / math.sqrt(2 * self.drift_tau * max(D, 1.0))
        else:  # a random walk of intensity drift_rate beyond drift_tau
            sig_v = self.drift_rate / math.sqrt(2 * self.drift_tau)
        vd = _ou(gen, N, 3, torch.tensor([sig_v, sig_v, sig_v / 3]), self.drift_tau, dt)
        drift = torch.cat((vd.new_zeros(1, 3), torch.cumsum(vd[:-1] * dt, 0)))
        params = {
            "kind": "human",
            "seed": self.seed,
            "tempo": tempo,
            "tempo_periods_s": periods,
            "tempo_amplitudes": amps,
            "delay_s": delay / fps,
            "anticipation": antic,
            "gains": dict(zip(PilotGains.names(), g.tolist())),
            "stick_noise": list(self.stick_noise),
            "drift_m": self.drift if self.drift_rate is None else self.drift_rate * math.sqrt(D),
            "drift_rate_m_per_sqrt_s": self.drift_rate,
            "duration_s": (length - 1) / fps,
        }
        return PilotPlan(s, s_dot, s_ddot, length, delay, antic, g, noise, drift, params)


def pilot_action(
    ref: Reference,
    s_dot: Tensor,
    s_ddot: Tensor,
    x: Tensor,
    omega: Tensor,
    gains: Tensor,
    state: "LawState",
    drift: Tensor,
    dt: float,
    model: dict[str, float] = PILOT_MODEL,
    omega0: float = NOMINAL_ROTOR_SPEED,
    rate_now: Tensor | None = None,
) -> tuple[Tensor, "LawState"]:
    """The control law of the module docstring, batched over ``(B,)``.

    Args:
        ref: the maneuver at the nominal times flown, ``maneuver.at(s)`` with ``s (B,)``.
        s_dot, s_ddot: ``(B,)`` derivatives of the nominal time (the reference's
            derivatives scale by them: ``v = v_ref(s) sdot``, ``a = a_ref(s) sdot^2 +
            v_ref(s) sddot``).
        x: ``(B, 13)`` the state the pilot acts on (measured, maybe delayed/extrapolated).
        omega: ``(B,)`` rad/s measured rotor speed.
        gains: ``(B, G)`` :class:`PilotGains` order.
        state: the law's memory, :class:`LawState` (position-error integral, touchdown).
        drift: ``(B, 3)`` setpoint drift ``delta_t`` (m).
        dt: control period (s), for the integral.
        model: nominal crude-model parameters the pilot inverts.
        omega0: nominal rotor speed (rad/s).
        rate_now: ``(B, 3)`` body rates for the rate loop (default: ``x``'s). A human
            pilot's reaction delay acts on ``x``; the rate loop is the helicopter's
            (flybarless) rate gyro, which reads the current rates.

    Returns:
        ``(u (B, 4) unclipped controls, LawState updated)``.
    """
    sd, sdd = s_dot[:, None], s_ddot[:, None]
    v_ref = ref.vel * sd
    a_ref = ref.acc * sd * sd + ref.vel * sdd
    w_ref = ref.rate * sd
    al_ref = ref.ang_acc * sd * sd + ref.rate * sdd
    G = lambda k: gains[:, _GI[k]]  # noqa: E731
    Gc = lambda k: gains[:, _GI[k], None]  # noqa: E731
    p, v, q, w = x[:, POS], x[:, VEL], x[:, QUAT], x[:, RATE]
    g_vec = x.new_tensor([0.0, 0.0, GRAVITY])
    ez = x.new_tensor([0.0, 0.0, 1.0])

    # 1. translation (in autorotation the sink rate is the rotor's, not the pilot's:
    # no vertical feedback)
    h = (-p[:, 2]).clamp(min=0.0)
    landing = ref.landing | (ref.autorotation & (h < G("flare_height")))
    auto = ref.autorotation & ~landing
    horiz = torch.where(auto[:, None], x.new_tensor([1.0, 1.0, 0.0]), x.new_tensor([1.0, 1.0, 1.0]))
    e_p = (ref.pos + drift - p) * horiz
    e_v = (v_ref - v) * horiz
    integral = (state.integral + e_p * dt).clamp(-5.0, 5.0)
    a_fb = Gc("pos") * e_p + Gc("vel") * e_v + Gc("integral") * integral
    # landing (flare): by height, not by the table: the ground speed fades with the
    # height below the flare height, sqrt(h / h_flare) (a run-on touchdown, stopped on
    # the ground), the sink rate follows the height, v_down = min(0.3 + k_h h, 4) (m/s)
    fade = (h / G("flare_height")).clamp(0.0, 1.0).sqrt()[:, None]
    v_down = (0.3 + G("sink_slope") * h).clamp(max=4.0)
    v_land = torch.cat((v_ref[:, :2] * fade, v_down[:, None]), -1)
    a_land = Gc("vel") * (v_land - v)
    a_fb = torch.where(landing[:, None], a_land, a_fb)
    a_ref = torch.where(landing[:, None], torch.zeros_like(a_ref), a_ref)
    # ... and flies by eye: the reference attitude is level at the reference heading
    xb = quat_rotate(ref.quat, x.new_tensor([1.0, 0.0, 0.0]).expand_as(p))
    half = 0.5 * torch.atan2(xb[:, 1], xb[:, 0])
    q_level = torch.stack((torch.cos(half), torch.zeros_like(half), torch.zeros_like(half), torch.sin(half)), -1)
    q_ref = torch.where(landing[:, None], q_level, ref.quat)
    v_ref = torch.where(landing[:, None], v_land, v_ref)
    n_fb = a_fb.norm(dim=-1, keepdim=True)
    a_fb = a_fb * (Gc("max_acc") / n_fb.clamp_min(1e-9)).clamp(max=1.0)
    a_des = a_ref + a_fb

    # 2. force needed (nominal drag and tail side force of the crude model)
    def drag(qq, vv, side):
        vb = quat_rotate_inv(qq, vv)
        db = torch.stack((model["A_x"] * vb[:, 0], model["A_y"] * vb[:, 1] + side, model["A_z"] * vb[:, 2]), -1)
        return quat_rotate(qq, db)

    # (the reference leaves the tail rotor's side force D_0 out: the tilt correction
    # below leans against it)
    f = a_des - g_vec - drag(q, v, model["D_0"])
    f_ref = a_ref - g_vec - drag(q_ref, v_ref, 0.0)

    # 3. desired attitude: reference tilted by the rotation f_ref -> f (bounded)
    cr = torch.linalg.cross(f_ref, f)
    ang = torch.atan2(cr.norm(dim=-1), (f_ref * f).sum(-1))
    tilt = G("max_tilt") * torch.tanh(ang / G("max_tilt"))
    fr2 = (f_ref * f_ref).sum(-1)
    wgt = fr2 / (fr2 + 4.0)  # no correction where the reference needs ~no force
    phi_c = (wgt * tilt / cr.norm(dim=-1).clamp_min(1e-12))[:, None] * cr
    q_des = quat_mul(quat_exp(phi_c), q_ref)

    # 4. signed thrust: the reference's feedforward plus the extra force along the
    # current up axis, bounded -> collective
    n = quat_rotate(q, -ez.expand_as(p))
    T = ref.thrust + (n * (f - f_ref)).sum(-1)
    T = torch.minimum(torch.maximum(T, G("thrust_min")), G("thrust_max"))
    sr = (omega / omega0).clamp(min=0.7) ** 2
    u4 = (-T / sr - model["D_4"]) / model["C_4"]
    # autorotation: collective governs rotor speed (lower collective -> faster rotor)
    u4_rotor = (G("auto_collective") + G("rotor") * (omega / omega0 - 0.9)).clamp(-0.05, 0.3)
    u4 = torch.where(auto, u4_rotor, u4)

    # 5. attitude -> rates -> angular accelerations -> inverse crude model
    e_R = quat_log(quat_mul(quat_conj(q), q_des))
    qe = quat_exp(e_R)
    K_R = torch.stack((G("att"), G("att"), G("att_yaw")), -1)
    K_w = torch.stack((G("rate"), G("rate"), G("rate_yaw")), -1)
    w_cmd = quat_rotate(qe, w_ref) + K_R * e_R
    if rate_now is not None:
        w = rate_now
    alpha = quat_rotate(qe, al_ref) + K_w * (w_cmd - w)
    pp, qq_, rr = w.unbind(-1)
    pc, qc, rc = w_cmd.unbind(-1)
    m = model
    # deviation from the crude model: the pilot feels the cyclic's angular acceleration
    # (not its steady rate) grow with thrust, ~ (K + T) / (K + g)
    auth = ((G("authority") + T) / (G("authority") + GRAVITY)).clamp(0.3, 2.0)
    # the rate damping B w is offset at the commanded rate, not the measured one: the
    # helicopter's own damping (which varies with thrust) stays in the loop
    u1 = (alpha[:, 0] / auth - m["B_x"] * pc - m["D_1"] - m["E_x"] * qq_ * rr) / (m["C_1"] * sr)
    u2 = (alpha[:, 1] / auth - m["B_y"] * qc - m["D_2"] - m["E_y"] * pp * rr) / (m["C_2"] * sr)
    u3 = (alpha[:, 2] - m["B_z"] * rc - m["D_3"] - m["E_z"] * pp * qq_) / (m["C_3"] * sr)
    u = torch.stack((u1, u2, u3, u4), -1)
    # landed (latched at the first touch): collective down, cyclic centred
    touched = state.touched | (landing & (h < 0.15) & (v[:, 2].abs() < 0.15))  # sink stopped by the ground
    u = torch.where(touched[:, None], u * u.new_tensor([0.0, 0.0, 1.0, 0.0]), u)
    return u, LawState(integral, touched)


class PilotBatch:
    """``B`` pilot plans flown together: stacks the plans and keeps the law's state
    (position-error integral, the delay line of measurements).

    ``act(j, state, omega)`` takes the measurement of frame ``j`` and returns the
    clipped controls ``(B, 4)`` to hold until frame ``j + 1``; ``engine_on (B,)`` is
    then the engine state the pilot wants (the program's, at its own time).
    """

    def __init__(self, maneuver: Maneuver, plans: Sequence[PilotPlan], fps: float, dtype=torch.float64, device=None):
        if not plans:
            raise ValueError("plans must hold at least one PilotPlan")
        self.maneuver = maneuver
        self.plans = list(plans)
        self.dt = 1.0 / fps
        N = max(p.s.shape[0] for p in plans)
        self.n_frames = N

        def stack(name, fill_last=True):
            out = []
            for p in plans:
                a = getattr(p, name)
                if a.shape[0] < N:
                    pad = a[-1:].expand(N - a.shape[0], *a.shape[1:]) if fill_last else a.new_zeros(N - a.shape[0], *a.shape[1:])
                    a = torch.cat((a, pad))
                out.append(a)
            return torch.stack(out).to(dtype=dtype, device=device)

        self.s = stack("s")
        self.s_dot = stack("s_dot", fill_last=False)
        self.s_ddot = stack("s_ddot", fill_last=False)
        self.noise = stack("noise")
        self.drift = stack("drift")
        self.gains = torch.stack([p.gains for p in plans]).to(dtype=dtype, device=device)
        self.delay = torch.tensor([p.delay for p in plans], device=device)
        self.antic = torch.tensor([p.anticipation for p in plans], dtype=dtype, device=device)
        self.lengths = torch.tensor([p.length for p in plans])
        self.law: LawState | None = None
        self.engine_on = None
        self.buf = None
        self._dtype, self._device = dtype, device

    def _delayed(self, x: Tensor, omega: Tensor) -> tuple[Tensor, Tensor]:
        """The measurement ``delay`` frames ago, extrapolated over ``anticipation x delay``
        (position by velocity, attitude by body rates)."""
        z = torch.cat((x, omega[:, None]), -1)
        D = int(self.delay.max())
        if self.buf is None:
            self.buf = z[:, None].expand(-1, D + 1, -1).clone()
        else:
            self.buf = torch.cat((z[:, None], self.buf[:, :-1]), 1)
        if D == 0:
            return x, omega
        zd = self.buf[torch.arange(z.shape[0], device=z.device), self.delay]
        xd, od = zd[:, :13], zd[:, 13]
        h = (self.antic * self.delay.to(x.dtype) * self.dt)[:, None]
        pos = xd[:, POS] + h * xd[:, VEL]
        quat = quat_mul(xd[:, QUAT], quat_exp(h * xd[:, RATE]))
        return torch.cat((pos, xd[:, VEL], quat, xd[:, RATE]), -1), od

    def act(self, j: int, state: Tensor, omega: Tensor) -> Tensor:
        """Controls ``(B, 4)`` in [-1, 1] for frame ``j`` from the measured ``state (B, 13)``
        and rotor speed ``omega (B,)``."""
        j = min(j, self.n_frames - 1)
        if self.law is None:
            self.law = LawState.zeros(state.shape[0], state.dtype, state.device)
        x, om = self._delayed(state, omega)
        ref = self.maneuver.at(self.s[:, j])
        self.engine_on = ref.engine_on
        # the vertical drift fades out near the ground (a pilot does not aim below it)
        drift = self.drift[:, j].clone()
        drift[:, 2] = drift[:, 2] * (-ref.pos[:, 2] / 10).clamp(0, 1)
        u, self.law = pilot_action(
            ref, self.s_dot[:, j], self.s_ddot[:, j], x, om, self.gains, self.law, drift, self.dt, rate_now=state[:, RATE]
        )
        return (u + self.noise[:, j]).clamp(-1.0, 1.0)
