# In-place rolls: the helicopter should stay at one position (paper section 5).
- kind: stay_in_place
  sigma: 0.25
