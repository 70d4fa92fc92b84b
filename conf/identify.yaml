# python -m heli_torch.workflows.identify root=DATASET out=PARAMS.json [key=value ...]
# Identify the crude model (survey eq. 1, eq. 12 with rotor=true) from recorded flights.
root: ???             # LeRobot dataset in the heli_torch schema (heli_torch.data.load_demos)
out: ???              # parameter JSON to write: {"params", "stderr", "fit", "dataset", "options"}
overwrite: false      # replace an existing out
rotor: false          # also fit the rotor-speed equation (needs observation.rotor_speed)
ridge: 0.0            # lambda_i >= 0 for every parameter (0 = plain least squares)
prior: null           # parameter JSON the ridge pulls toward (flat or under "params"); null = zero
holdout: 0.2          # fraction of episodes held out to score the open-loop prediction error
horizon_s: 1.0        # prediction horizon (s)
method: rk4_consistent  # rk4_consistent | finite_difference
window: null          # intervals per regression sample (null = 0.5 s worth)
kernel: box           # box | savgol
