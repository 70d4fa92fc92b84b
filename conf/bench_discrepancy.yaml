# python benchmarks/bench_discrepancy.py -m effect=translational_lift,none,cg_offset+wind seed=0,1,2 hydra/launcher=joblib
# python benchmarks/bench_discrepancy.py summarise=true          # prints the table from results_dir
defaults:
  - _self_

effect: translational_lift   # an effect id (heli_torch.discrepancy.EFFECTS), "none", or "a+b" for a pair
seed: 0
quick: false                 # smaller recordings (4 flights + 2 low hovers of 20 s instead of 6 + 2 of 30 s)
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
