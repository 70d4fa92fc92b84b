# The default human-like pilot family (heli_torch.sim.pilot.HumanPilot defaults; null = the default).
# Demos last about 0.85-1.15x nominal, rate varies +-5-15 % within the flight, reaction delay 0.1-0.2 s,
# gains +-20 % (log-normal), setpoint wander ~1.3 m by the end of the maneuver.
stick_noise: null     # e.g. [0.05,0.05,0.03,0.15]: identification flights with an excited collective
