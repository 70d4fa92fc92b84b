# python train.py [key=value ...]   (Hydra; see README "Trajectory learning")
defaults:
  - _self_

dataset:
  root: null          # a LeRobot demo dataset in the heli_torch schema; null = fly demos first
  repo_id: null       # default: the name of the root folder
  episodes: null      # episode indices to learn from (e.g. [0,2,4]: leave out crashed demos); null = all
  keep_best: null     # N: learn, rank the demos by their fit to the learned trajectory, learn again from the best N
  maneuver: flip      # for the built-in default dataset (root: null)
  n_demos: 5
  seed: 0

out_dir: null         # null = the Hydra run dir (outputs/train/<date>/<time>)
overwrite: false      # replace the outputs of an existing out_dir
resume: false         # continue an interrupted run in out_dir from its checkpoint.pt

model:
  # auto: a crude model identified on the demos themselves (or on model.ident_root) against the project's
  #       default (conf/identified/sim_crude.json), whichever predicts held-out demos better over 1 s;
  # a path: that parameter JSON (python -m heli_torch.identify output, or diagnose.py's augmented_model.json),
  #       with a warning when it predicts the demos 3x worse than a model identified on them; null: XCell defaults
  params: auto
  ident_root: null    # identification flights (a dataset) for params=auto, instead of the demos
  rotor: false        # the rotor-speed extension (needs observation.rotor_speed)
  learn: false        # true (experimental, biased: see README "model learning"): learn the crude model's parameters with the trajectory (gradient steps on the smoother's
                      #       likelihood inside EM); written to out_dir/model.json (identify's format)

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
  alignment_drift: centered   # centered (default: the drift estimate cannot hold a misalignment) | estimate (the paper's) | none
  demo_noise: shared  # shared | per_demo (a learned noise scale per demo: badly flown demos count less)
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
