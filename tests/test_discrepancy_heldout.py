"""The two held-out misnamings of issue 11, reproduced in the project's simulator and
checked against the truth the simulator concealed:

* rotor-speed droop (a first-order lag of rotor speed behind collective and cyclic
  load, thrust ~ Omega^2) with the rotor speed *not recorded* (13-D states) was named
  ``quadratic_drag``: it must be named ``rotor_speed_droop``, and nothing else;
* a payload growing 20 % over 60 s while the flights start with a low hover was named
  ``mass_change`` plus a spurious ``ground_effect``: it must be ``mass_change`` alone.

Flights of the foreign kind (:func:`heli_torch.workflows.scenarios.mission_flights`:
a low hover within a metre of the ground, climbs, legs, turns; sensor noise, gusts),
all candidates, the baseline identified on the same recordings (so it has absorbed what
it can of the effect). Shorter than the benchmark's missions (CI time); the benchmark
(``benchmarks/bench_discrepancy.py effect=rotor_speed_droop@lag,mass_change@ramp
flights=missions``) runs them at full length over seeds. The droop flies 25 s (named
alone for seeds 0-5 at 25, 30 and 40 s); the mass ramp keeps its 60 s, over which the
payload grows by its 20 % (the ramp's rate is fixed: a shorter flight is a smaller effect).
The simulator flies under ``torch.inference_mode`` (the same recordings, bit for bit,
with less per-op overhead); discovery runs on ordinary tensors, as it always does.
"""

from __future__ import annotations

import pytest
import torch

from heli_torch.discrepancy import discover
from heli_torch.state import STATE_DIM
from heli_torch.workflows.scenarios import make_recordings


@pytest.mark.parametrize(
    "effect,duration_s",
    [("rotor_speed_droop@lag", 25.0), ("mass_change@ramp", 60.0)],
)
def test_held_out_kinds_are_named_alone(effect, duration_s):
    with torch.inference_mode():
        rec = make_recordings(effect, seed=0, episodes=2, duration_s=duration_s, flights="missions")
    states, actions, lengths = rec.states.clone(), rec.actions.clone(), rec.lengths.clone()  # ordinary tensors again
    assert states.shape[-1] == STATE_DIM  # no rotor-speed (or mass) channel in the recordings
    d = discover(states, actions, rec.dt, lengths, holdout=0.0, evaluate=False)
    found = [f["effect"] for f in d.findings]
    truth = effect.split("@")[0]
    assert found == [truth], found  # named first, with no stand-in (quadratic_drag, ground_effect) beside it
    assert d.findings[0]["variance_explained"] > 0.1
