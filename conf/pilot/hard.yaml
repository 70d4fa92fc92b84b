# A hard pilot family (python -m heli_torch.workflows.make_demos pilot=hard ...): the timing and drift that
# recordings from other pilots show (issue 10).
tempo_spread: 0.1        # overall tempo exp(0.1 z), z clipped to +-2: demos last 0.8-1.2x nominal
local_tempo: 0.15        # three sinusoids of the log-rate, each 0.05-0.15: rate varies up to ~+-35 % within a flight
tempo_periods: [5.0, 40.0]  # ... with periods 5-40 s: slow warps, a demo drifts up to ~1 s from a linear stretch
delay: [0.04, 0.12]      # reaction delay 40-120 ms
gain_spread: 0.2         # gains x exp(0.2 z): +-20 %
drift_rate: 0.3          # setpoint wander: a random walk of 0.3 m/sqrt(s) (horizontal; a third of it vertically)
drift_tau: 1.0           # ... beyond 1 s (an integrated OU velocity)
stick_noise: null
