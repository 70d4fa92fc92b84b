# python -m heli_torch.workflows.make_demos maneuver=flip n_demos=5 root=DIR seed=0 [key=value ...]
# Flies n_demos human-like demonstrations (heli_torch.sim.pilot.HumanPilot) of a maneuver
# in the simulator and writes them as a LeRobot dataset at `root`, with the ground-truth
# sidecar (<root>.truth.json / .truth.safetensors) next to it.
defaults:
  - sim: default      # the world: conf/sim/default.yaml; override e.g. sim.wind.enabled=false
  - pilot: default    # the pilot family: conf/pilot/default.yaml, or pilot=hard (conf/pilot/hard.yaml)
  - _self_

maneuver: flip        # hover | flip | roll | tictoc | loop | autorotation | airshow
n_demos: 5
root: null            # required: the dataset directory
seed: 0               # simulator seed (wind, sensor noise); pilot k uses seed 1000 * seed + k
fps: 50               # recording rate (Hz); physics runs at sim.physics_hz
overwrite: false      # replace an existing dataset (and its sidecar)
