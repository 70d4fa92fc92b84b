# In-place rolls: the helicopter should stay at one position (paper section 5).
# Not applied by priors=auto (no set is named "roll"): in this simulator the intended
# roll (what the perfect pilot flies from the program) is not in place: its position
# spread is 5.06 m (measured on outputs/bench_demos/roll). With this prior the learned
# roll is 5.03 m RMS from the intended one, without it 1.09 m (demos 1.06-3.3 m).
# Use priors=roll_in_place for recordings of rolls that are flown in place.
- kind: stay_in_place
  sigma: 0.25
