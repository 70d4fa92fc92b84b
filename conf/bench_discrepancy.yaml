# python benchmarks/bench_discrepancy.py -m effect=translational_lift,none,cg_offset+wind seed=0,1,2 hydra/launcher=joblib
# python benchmarks/bench_discrepancy.py summarise=true          # prints the table from results_dir
defaults:
  - _self_

effect: translational_lift   # effect spec (heli_torch.workflows.scenarios): an id, "none", "a+b(+c)", "name@variant"
seed: 0
flights: excitation          # excitation (identification flights + 2 low hovers) or missions (foreign-kind missions)
mode: identify               # the simulation diagnosed: identify | sim (crude form, fixed) | env (HeliTorch-v0 effects off) | file (foreign)
foreign: null                # a pack of /work/shared/foreign (none, wind, translational_lift, ground_effect) instead of a simulation
quick: true                  # smaller recordings (4 flights + 2 low hovers of 20 s, or 3 missions of 80 s)
results_dir: ${oc.env:HELI_TORCH_ROOT,.}/benchmarks/results/discrepancy
summarise: false             # read results_dir and print the table instead of running a case
sindy_threshold: 0.1         # PySINDy STLSQ threshold (normalised columns)
threads: 1

hydra:
  run:
    dir: outputs/bench_discrepancy/${now:%Y-%m-%d}/${now:%H-%M-%S}
  sweep:
    dir: outputs/bench_discrepancy/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}
  job:
    chdir: false
