# In-place flips: the helicopter should stay at one position (paper section 5).
# Not applied by priors=auto (no set is named "flip"), like roll_in_place: in this simulator
# the intended flip (what the perfect pilot flies from the program) is not in place (position
# spread 1.60 m), and the prior pulls the learned flip away from it: 1.36 m RMS from the
# intended flip with the prior against 0.96 m without (default pilots; hard pilots 1.28 against
# 0.71 m, the demos' mean at true timing 0.71 m; benchmarks/bench_trajectory.py).
# Use priors=flip_in_place for recordings of flips that are flown in place.
- kind: stay_in_place
  sigma: 0.25
