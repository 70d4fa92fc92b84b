# python diagnose.py [data.root=DIR out_dir=DIR key=value ...]   (Hydra)
# With no arguments: a built-in demonstration (simulator recordings with a concealed effect).
defaults:
  - _self_

data:
  root: null            # LeRobot dataset in the heli_torch schema (any flights); null = built-in demo
demo:                   # the built-in demonstration (data.root: null)
  effects: [translational_lift]   # concealed effect(s) switched on in the simulator (heli_torch.discrepancy.scenarios)
  seed: 0
  episodes: 6           # identification flights at 30 m
  low_hover: 2          # hovers about 1 m above the ground
  duration_s: 30.0

out_dir: null           # null = the Hydra run dir (outputs/diagnose/<date>/<time>)
overwrite: false

model:                  # the simulation model to diagnose
  source: identify      # identify: crude model identified from the same (training) recordings
                        # file: crude parameters from `params` (python -m heli_torch.identify output)
                        # sim: the crude form of the simulator config `sim` (its `base` parameters)
  params: null
  sim: {}               # SimConfig overrides (heli_torch.sim.SimConfig.from_dict) for source=sim

holdout: 0.25           # fraction of episodes held out for the fit before/after
horizon_s: 1.0          # multi-step prediction horizon (s)
candidates: null        # effect ids to consider (null = all)
selection:              # heli_torch.discrepancy.SelectionOptions
  min_gain: 0.04
  alpha: 1.0e-06
  max_terms: 4
  unexplained_ratio: 4.0
figures: true
threads: null

hydra:
  run:
    dir: outputs/diagnose/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
