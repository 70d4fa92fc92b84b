# Tail-down tic-toc: pitching back and forth in place (paper section 5).
- kind: stay_in_place
  sigma: 0.3
