# Vertical loops lie in one vertical plane; the demos fly north (normal = east).
- kind: plane
  normal: [0.0, 1.0, 0.0]
  sigma: 0.25
