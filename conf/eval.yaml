# python eval.py [learned=DIR] [out_dir=DIR] [key=value ...]   (Hydra)
# The schema (keys, types, defaults) is heli_torch.workflows.config.EvalConfig: an unknown key is an error.
defaults:
  - eval_schema
  - _self_

learned: null         # a train.py output dir; null = learn a flip first (or reuse out_dir/learned)
out_dir: null         # null = the Hydra run dir
overwrite: false
# rows of the paper's comparison, flown in this order with the same seed (see
# heli_torch/workflows/evaluate.py): demos (a, scored from the sidecar), hand (b: the
# maneuver program + crude model), crude (c: learned + crude), local (d: learned + local
# models), refit (e: local models refitted with the controller's own flights, `refits` rounds)
compare: [demos, hand, crude, local, refit]
refits: 1
seed: 0
threads: 1            # control loops are per-op-overhead bound: 1 thread is fastest
env:
  id: HeliTorch-v0    # any gymnasium env of the project's conventions
  entry_point: null   # MODULE:CLASS to register env.id on the fly
  kwargs: {}          # passed to gymnasium.make; HeliTorch-v0 gets dt=0.02 unless given here
                      # (heli_torch.workflows.evaluate.PROJECT_ENV_DEFAULTS); another env only what is given
model:
  params: null        # rows hand/crude fly with this model instead of the learned dir's: a crude-parameter JSON or
                      # diagnose.py's augmented_model.json (13-D: terms without hidden states)
control:
  dt: 0.05            # re-solve period (s): 20 Hz, paper section 5.3
  horizon: 40         # 2 s
  iters_per_step: 1
  weights: {pos: 1.0, vel: 0.3, att: 5.0, rate: 0.3, control: 0.5, control_rate: 2.0}
train:                # used when learned is null (see conf/train.yaml)
  dataset: {root: null, maneuver: flip, n_demos: 5, seed: 0}
  model: {params: "${oc.env:HELI_TORCH_ROOT,${hydra:runtime.cwd}}/conf/identified/sim_crude.json"}
  priors: auto
  priors_library: null
  learning: {max_iters: 10}
  local_models: {sigma_s: 1.0, ridge: 300.0}
  progress: false
hydra:
  run:
    dir: outputs/eval/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
