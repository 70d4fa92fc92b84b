# python train.py [key=value ...]   (Hydra; see README "Trajectory learning")
# The schema (keys, types, defaults) is heli_torch.workflows.config.TrainConfig: an unknown key is an error,
# and tests/test_config.py checks that the values below are its defaults.
defaults:
  - train_schema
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
  #       default (conf/identified/sim_crude.json): trajectory learning takes whichever predicts held-out demos
  #       better over 1 s; the controller (eval.py, the local models' prior) keeps the default unless it predicts
  #       the demos 3x worse (closed-loop demos bias the control gains; with ident_root: the better predictor);
  # a path: that parameter JSON (python -m heli_torch.workflows.identify output, or diagnose.py's augmented_model.json),
  #       with a warning when it predicts the demos 3x worse than a model identified on them; null: XCell defaults
  params: auto
  ident_root: null    # identification flights (a dataset) for params=auto, instead of the demos
  rotor: false        # true is refused: trajectory learning is 13-state; the rotor-speed model is heli_torch.workflows.autorotation's
  learn: false        # true: learn the crude model's parameters from the demos (maximum likelihood of each demo as a flight with its recorded
                      #       controls, EM through the extended smoother, from least squares on the demos; README "model learning"),
                      #       then the trajectory with it; written to out_dir/model.json (identify's format)
  residual: 0         # with learn=true: H > 0 learns a neural residual on the crude accelerations with it (an MLP 13 -> H -> 6;
                      #       heli_torch.dynamics.residual; README "A learned residual"); model.json then holds the residual model

# prior knowledge (paper 2.2.3): "auto" = conf/prior_sets/<task>.yaml if it exists, else none;
# a name = that file (e.g. priors=none);
# or a list of {kind: stay_in_place|plane|altitude|custom, sigma, start, end, value, normal, fn}
priors: auto

learning:             # heli_torch.inference.trajectory.TrajectoryLearningConfig (every field; its docstrings say more)
  factor: 2           # hidden steps per demo frame (the paper's 2)
  max_step: 3         # tau steps in 1..max_step
  init_step_probs: null   # initial d (max_step numbers); null = uniform
  max_iters: 10
  min_iters: 3
  tol: 1.0e-05        # relative change of the objective that ends EM (with no tau change)
  relinearize_first: 3    # extra smoother passes on the first iteration (iterated EKS)
  alignment: hard     # hard (the paper's DP) | soft (soft-DTW posteriors)
  alignment_drift: tracking   # tracking (default: centered, and a demo's positions weigh no more than its own tracking error allows) | centered (the drift estimate cannot hold a misalignment) | estimate (the paper's) | none
  demo_noise: shared  # shared | per_demo (a learned noise scale per demo: badly flown demos count less)
  gamma: 1.0          # soft-DTW temperature
  band: 0.15          # DP band on the first alignment step, fraction of T (null = full DP)
  band_adapt: true    # then 4x the last step's largest move, at least band_min x T
  band_min: 0.01
  bias: true          # the bias terms beta_t
  drift: true         # the per-demo drift delta^k_t
  covariance: full    # full (the learned noise covariances whole) | diag (their diagonals only)
  learn_noise: true
  learn_drift_noise: false    # the drift's random walk is prior knowledge (drift_rate)
  drift_rate: 0.2     # the demos' drift random walk, m/sqrt(s) (prior knowledge: how fast the pilots wander)
  sigma_drift: 0.01   # the same per hidden step (m), used when drift_rate is null
  drift_tau: null     # the drift's time constant, s (null = the paper's random walk; a drift that reverts spreads drift_rate sqrt(tau/2) at most)
  sigma_state: [0.005, 0.005, 0.005, 0.02, 0.02, 0.02, 0.003, 0.003, 0.003, 0.05, 0.05, 0.05]   # initial process noise stds
  sigma_control: 0.03
  sigma_bias: [0.1, 0.1, 0.2, 0.5, 0.5, 0.5]
  sigma_obs_state: [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1, 0.3, 0.3, 0.3]                # initial observation noise stds
  sigma_obs_control: 0.1
  sigma_obs_bias: [2.0, 2.0, 3.0, 5.0, 5.0, 5.0]
  prior_state: 10.0   # std of the initial state around its initial guess
  prior_bias: 2.0
  prior_drift: 1.0
  noise_floor: 1.0e-04    # relative floor on learned variances
  smoother: auto      # E-step smoother: auto (information on CPU, parallel-in-time elsewhere) | information | parallel
  model_iters: 10     # model.learn=true: L-BFGS iterations of the model's parameters and noise per iteration of the demos' EM
  model_em_iters: 10  # model.learn=true: EM iterations of the model on the demos as flights (before the trajectory)
  model_select: prediction  # model.learn=true: keep the last iterate that predicts the demos over 1 s within 5 % of least squares, else least squares (likelihood: the last)
  model_sensor_colour: true  # model.learn=true: model each sensor channel's error as an AR(1) process (correlated over time) under a white part (false: white sensor noise)

local_models:         # paper section 4; null to skip
  sigma_s: 1.0        # time bandwidth of the weights exp(-(t - t')^2 / sigma^2), s
  ridge: 300.0        # pull toward the crude model, in samples (see heli_torch/models/local.py); "cv" = per-axis cross-validation

dtype: float64
device: cpu
threads: 1            # small-op workloads: 1 intra-op thread is fastest on few cores
native_threads: null  # the native kernels' threads (the smoother takes up to 2); null = up to the CPUs this process may use, the smoother picking 1 or 2 per call from its own timings
tensorboard: true
progress: true

hydra:
  run:
    dir: outputs/train/${now:%Y-%m-%d}/${now:%H-%M-%S}
  job:
    chdir: false
