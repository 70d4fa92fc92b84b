"""Maneuvers: programs a pilot flies, indexed by nominal time ``s`` (seconds).

A :class:`Maneuver` is a table on a fine grid of nominal time (``dt = 0.01 s``) of

* reference position, velocity, acceleration (NED; m, m/s, m/s^2),
* reference attitude ``q`` (body -> NED), body rates ``w`` and angular accelerations,
* the signed specific thrust feedforward ``thrust`` (m/s^2) along the body up axis
  ``n = -z_body`` (negative: inverted, pushing with negative collective): by default
  ``f . n`` with ``f = a - g e_down - a_drag`` the rotor force per unit mass the
  reference needs; in-place rotations (flips, rolls, tic-tocs) design it instead, since
  a rotor edge-on to gravity cannot hold altitude: ``T = g c (1 + (k - 1) rho)`` with
  ``c = n . e_up``, ``rho`` the rotation rate relative to its peak, ``k = k_up`` upright
  and ``k_inv`` inverted chosen so that the mean vertical force over a rotation is ``g``
  (``k_up + k_inv = 4`` for a steady rotation),
* ``engine_on``, ``autorotation`` (collective governs rotor speed, not thrust) and
  ``landing`` (the sink rate follows the height above ground, not the table),

plus prior knowledge for trajectory learning (paper section 5): ``stay_in_place``
windows (in-place flips, rolls, tic-tocs: ``0 = p(z_t) + omega``) and ``planes``
(loops, split-S and stall-turns lie in a vertical plane: ``c = N . p(z_t) + omega``).

The tables are built from pieces (hover, accelerate, arcs, rotations about a body
axis, ballistic segments, ...) that continue from where the last one ended. Pieces
give the velocity; it is smoothed (Gaussian, ``sigma = 0.08 s``) and integrated to
the position, differentiated to the acceleration. The attitude of translational
pieces is the "flat" one that points the rotor along the needed force ``f`` at the
current heading; aerobatic pieces prescribe it (a schedule of rotations about body
axes), blended with the flat one over 0.3 s where a run of them starts and ends.
The reference is not exactly flyable (no hand-made trajectory is; that is the paper's
point): the intended trajectory is what a perfect pilot actually flies from it.
"""

from __future__ import annotations

import functools
import math
from typing import Callable

from ..state import GRAVITY
from .program import _Program
from .reference import NOMINAL_DRAG, Maneuver, Plane, Reference

__all__ = ["Maneuver", "Reference", "Plane", "MANEUVERS", "get_maneuver", "NOMINAL_DRAG"]


# --------------------------------------------------------------------------- the maneuvers


def hover(duration: float = 10.0, altitude: float = 25.0) -> Maneuver:
    """Hold a level hover at ``altitude`` m for ``duration`` s."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(duration)
    return p.build("hover", "level hover in place")


def flip(n: int = 3, rate: float = 2.5, altitude: float = 25.0, pause: float = 1.5) -> Maneuver:
    """``n`` in-place back flips about the pitch axis (nose up, over the back) at a
    peak pitch rate ``rate`` rad/s, from and back to hover."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(pause)
    p.rotate("pitch", 2 * math.pi * n, rate, f"flip_x{n}")
    p.level_out()
    p.hover(pause)
    return p.build("flip", f"{n} in-place flips (pitch axis)")


def roll(n: int = 2, rate: float = 1.6, altitude: float = 25.0, pause: float = 1.5) -> Maneuver:
    """``n`` in-place rolls (right wing down first) at a peak roll rate ``rate`` rad/s."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(pause)
    p.rotate("roll", 2 * math.pi * n, rate, f"roll_x{n}")
    p.level_out()
    p.hover(pause)
    return p.build("roll", f"{n} in-place rolls (roll axis)")


def tictoc(cycles: int = 3, amplitude: float = 1.12, period: float = 2.6, altitude: float = 30.0) -> Maneuver:
    """Tail-down tic-toc: the nose swings from level to ``2 amplitude`` rad (past
    vertical, tail down) and back, ``cycles`` times, in place (see
    :meth:`_Program.tictoc`)."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(1.5)
    p.tictoc(cycles, amplitude, period)
    p.level_out()
    p.hover(1.5)
    return p.build("tictoc", f"tail-down tic-toc, {cycles} swings")


def loop(n: int = 2, radius: float = 6.0, speed: float = 11.5, altitude: float = 20.0) -> Maneuver:
    """Forward flight, then ``n`` vertical loops of ``radius`` m entered at ``speed``
    m/s, then back to hover. The loops lie in one vertical plane."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(1.0)
    p.accelerate(4.0, speed)
    p.cruise(1.0)
    p.arc(2 * math.pi * n, radius, name=f"loop_x{n}")
    p.level_out()
    p.cruise(0.5)
    p.accelerate(3.5, 0.0, name="decelerate")
    p.hover(1.0)
    return p.build("loop", f"{n} vertical loops, radius {radius} m")


def autorotation(altitude: float = 60.0, speed: float = 9.0, sink: float = 5.0, settle: float = 3.0) -> Maneuver:
    """Autorotation landing: forward flight at ``altitude`` m, engine off, a glide at
    ``speed`` m/s forward and about ``sink`` m/s down with the collective governing
    rotor speed (``autorotation``), nominally down to (and past) the ground, then
    ``settle`` s on it (``landing``). The pilot flares by height, not by the table (see
    :func:`~.pilot.pilot_action`): below its flare height it trades the forward speed
    away (nose up) and lets the sink rate follow the height, touching down on rotor
    energy. Ground at pos_d = 0."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(1.0)
    p.accelerate(3.0, speed, name="enter")
    p.cruise(1.0)
    p.set_engine(False)
    p.set_autorotation(True)
    p.accelerate(3.5, speed, climb=-sink, name="enter_glide")
    h_now = -float(p.position()[2])
    # the glide runs on past the nominal ground contact (a brisk pilot's table time runs
    # ahead of the physics), then the rollout stops on the ground
    p.cruise(max(h_now / (0.6 * sink), 0.5), name="glide")
    p.set_autorotation(False)
    p.set_landing(True)
    p.accelerate(1.5, 0.0, name="rollout")
    p.hover(settle, name="landed")
    return p.build("autorotation", "engine-off autorotation, flare and touchdown")


def racetrack(speed: float = 8.0, turn_time: float = 5.0, straight: float = 3.0, climb: float = 2.0, altitude: float = 25.0) -> Maneuver:
    """About 30 s of forward flight around an oval: from hover, accelerate north to
    ``speed`` m/s, a 180 deg right turn of ``turn_time`` s that climbs (peak ``climb``
    m/s up), a straight leg south, a 180 deg right turn that dips (peak ``climb`` m/s
    down), a straight leg north, then decelerate to hover. Timing shows in the states
    through the turns (bank, yaw rate, velocity direction) and hardly on the straights:
    a maneuver where demos' time warps are long and only partly observable."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(1.5)
    p.accelerate(4.0, speed)
    p.cruise(straight)
    p.turn(turn_time, math.pi, climb=climb, name="turn_climb")
    p.cruise(straight)
    p.turn(turn_time, math.pi, climb=-climb, name="turn_dip")
    p.cruise(straight)
    p.accelerate(4.0, 0.0, name="decelerate")
    p.hover(1.5)
    return p.build("racetrack", f"oval at {speed} m/s: a climbing and a dipping 180 deg turn")


def airshow(altitude: float = 40.0) -> Maneuver:
    """About two minutes, flown back and forth along the north axis: split-S,
    stall-turn, two loops, flips, rolls, tic-toc, inverted hover, pirouette, an axial
    roll in forward flight, a last loop, and back to the start."""
    p = _Program(pos=(0.0, 0.0, -altitude))
    p.hover(2.0)
    # split-S: half roll to inverted, half loop down, out heading south
    p.accelerate(4.0, 9.0)
    p.cruise(1.0)
    p.rotate("roll", math.pi, 1.6, "split_s_roll", in_place=False)
    p.arc(math.pi, 8.0, eta=0.3, name="split_s_arc")
    p.level_out()
    p.accelerate(3.0, 10.0)
    p.cruise(1.0)
    # stall-turn: pull up to vertical, pivot at the top, dive, pull out heading north
    p.arc(math.pi / 2, 6.0, eta=0.5, name="stall_turn_up")
    V = float(p.v.norm())
    p.ballistic(max(V / GRAVITY - 0.4, 0.1), name="stall_turn_climb")
    p.ballistic(0.8, pivot=math.pi, name="stall_turn_pivot")
    p.ballistic(0.6, name="stall_turn_dive")
    p.arc(math.pi / 2, 6.0, eta=0.5, name="stall_turn_out")
    p.level_out()
    # loops
    p.accelerate(3.0, 11.5)
    p.cruise(1.0)
    p.arc(4 * math.pi, 6.0, name="loops_x2")
    p.level_out()
    p.cruise(0.5)
    p.accelerate(4.0, 0.0, name="decelerate")
    p.hover(2.0)
    # in-place aerobatics
    p.rotate("pitch", 4 * math.pi, 2.5, "flips_x2")
    p.level_out()
    p.hover(2.0)
    p.rotate("roll", 4 * math.pi, 1.6, "rolls_x2")
    p.level_out()
    p.hover(2.0)
    p.tictoc(2, 1.12, 2.6)
    p.level_out()
    p.hover(2.0)
    # inverted hover
    p.rotate("roll", math.pi, 1.6, "roll_to_inverted")
    p.hover(4.0, name="inverted_hover")
    p.rotate("roll", -math.pi, 1.6, "roll_to_upright")
    p.level_out()
    p.hover(2.0)
    p.pirouette(6.0, 1.5, name="pirouette_to_south")
    p.hover(2.0)
    # axial roll in forward flight (heading south), a last loop, back to the start
    p.accelerate(4.0, 10.0)
    p.cruise(1.0)
    p.rotate("roll", 2 * math.pi, 1.6, "axial_roll", in_place=False)
    p.level_out()
    p.accelerate(2.0, 11.5)
    p.cruise(1.0)
    p.arc(2 * math.pi, 6.0, name="loop")
    p.level_out()
    p.cruise(0.5)
    p.accelerate(4.0, 0.0, name="decelerate")
    p.hover(1.0)
    p.move_to(14.0, (0.0, 0.0, -altitude), name="return")
    p.hover(2.0)
    return p.build("airshow", "split-S, stall-turn, loops, flips, rolls, tic-toc, inverted hover, pirouette, axial roll")


MANEUVERS: dict[str, Callable[..., Maneuver]] = {
    "hover": hover,
    "flip": flip,
    "roll": roll,
    "tictoc": tictoc,
    "loop": loop,
    "racetrack": racetrack,
    "autorotation": autorotation,
    "airshow": airshow,
}


@functools.lru_cache(maxsize=32)
def _cached(name: str, items: tuple) -> Maneuver:
    return MANEUVERS[name](**dict(items))


def get_maneuver(name: str, **kwargs) -> Maneuver:
    """The maneuver ``name`` from :data:`MANEUVERS` (built once per keyword set).

    Raises:
        ValueError: unknown name (the message lists the valid ones).
    """
    if name not in MANEUVERS:
        raise ValueError(f"unknown maneuver {name!r}; expected one of {sorted(MANEUVERS)}")
    return _cached(name, tuple(sorted(kwargs.items())))
