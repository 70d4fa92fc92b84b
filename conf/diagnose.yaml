# python diagnose.py [data.root=DIR out_dir=DIR key=value ...]   (Hydra)
# With no arguments: a built-in demonstration (simulator recordings with a concealed effect).
# The schema (keys, types, defaults) is heli_torch.workflows.config.DiagnoseConfig: an unknown key is an error.
defaults:
  - diagnose_schema
  - _self_

data:
  root: null            # LeRobot dataset in the heli_torch schema (any flights); null = built-in demo
demo:                   # the built-in demonstration (data.root: null)
  effects: [translational_lift]   # concealed effect(s) switched on in the simulator (heli_torch.workflows.scenarios;
                                  # "name@variant", e.g. rotor_speed_droop@lag, mass_change@ramp)
  seed: 0
  flights: excitation   # excitation: identification flights at 30 m (+ low hovers); missions: foreign-kind missions
  episodes: 6           # identification flights at 30 m (or missions)
  low_hover: 2          # hovers about 1 m above the ground (excitation flights only)
  duration_s: 30.0

out_dir: null           # null = the Hydra run dir (outputs/diagnose/<date>/<time>)
overwrite: false

model:                  # the simulation model to diagnose
  source: identify      # identify: crude model identified from the same (training) recordings (refitted with every term)
                        # file: crude parameters from `params` (python -m heli_torch.identify output), kept fixed
                        # sim: the crude form of the simulator config `sim` (its `base` parameters), kept fixed
                        # env: a simulator, the gymnasium env `env` below, replayed at the recorded states
  params: null
  sim: {}               # SimConfig overrides (heli_torch.sim.SimConfig.from_dict) for source=sim
  refit: null           # null: refit the crude parameters only when identified here; true/false to force (file/sim)
env:                    # model.source=env: any gymnasium env of the project's conventions (dt, reset(options={"state": x}))
  id: null              # e.g. HeliTorch-v0
  entry_point: null     # MODULE:CLASS to register env.id on the fly
  vector_entry_point: null  # optional MODULE:CLASS of its vector form (a batched replay; HeliTorch-v0 has one)
  kwargs: {}            # passed to gymnasium.make (HeliTorch-v0: config, dt, ...)
augmented_env_id: null  # id the augmented simulation is registered under (default <env id>-Augmented-v0)

holdout: 0.25           # fraction of episodes held out for the fit before/after
horizon_s: 1.0          # multi-step prediction horizon (s)
candidates: null        # effect ids to consider (null = all)
selection:              # heli_torch.discrepancy.SelectionOptions
  min_gain: 0.04
  alpha: 1.0e-06
  max_terms: 4
  unexplained_ratio: 4.0
  relinearise: 4        # passes re-linearising the terms at the joint model (0: the identified crude model's constants, no composition)
figures: true
threads: null

hydra:
  run:
    dir: outputs/diagnose/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
