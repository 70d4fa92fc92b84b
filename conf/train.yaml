# python train.py [key=value ...]   (Hydra; see README "Trajectory learning")
defaults:
  - _self_

dataset:
  root: null          # a LeRobot demo dataset in the heli_torch schema; null = fly demos first
  repo_id: null       # default: the name of the root folder
  episodes: null      # episode indices to learn from (e.g. [0,2,4]: leave out crashed demos); null = all
  maneuver: flip      # for the built-in default dataset (root: null)
  n_demos: 5
  seed: 0

out_dir: null         # null = the Hydra run dir (outputs/train/<date>/<time>)
overwrite: false      # replace the outputs of an existing out_dir
resume: false         # continue an interrupted run in out_dir from its checkpoint.pt

model:
  params: ${oc.env:HELI_TORCH_ROOT,${hydra:runtime.cwd}}/conf/identified/sim_crude.json   # crude model identified on simulator flights
  rotor: false

# prior knowledge (paper 2.2.3): "auto" = conf/prior_sets/<task>.yaml if it exists, else none;
# a name = that file (e.g. priors=none);
# or a list of {kind: stay_in_place|plane|altitude|custom, sigma, start, end, value, normal, fn}
priors: auto

learning:             # heli_torch.inference.trajectory.TrajectoryLearningConfig
  factor: 2
  max_iters: 10
  alignment: hard     # hard | soft
  gamma: 1.0
  band: 0.15
  bias: true
  drift: true
  covariance: diag
  smoother: auto      # E-step smoother: auto (information on CPU, parallel-in-time elsewhere) | information | parallel

local_models:         # paper section 4; null to skip
  sigma_s: 1.0        # time bandwidth of the weights exp(-(t - t')^2 / sigma^2), s
  ridge: 300.0        # pull toward the crude model, in samples (see heli_torch/models/local.py); "cv" = per-axis cross-validation

dtype: float64
device: cpu
threads: 1            # small-op workloads: 1 intra-op thread is fastest on few cores
tensorboard: true
progress: true

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
