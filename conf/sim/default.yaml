# Simulator world (heli_torch.sim.SimConfig.to_dict() of the defaults).
# Every effect has `enabled`; SimConfig.from_dict(cfg) rejects unknown keys.
# Regenerate: python -c "import yaml; from heli_torch.sim import SimConfig; print(yaml.safe_dump(SimConfig().to_dict(), sort_keys=False))"
physics_hz: 200.0
mass: 5.0
inertia: [0.18, 0.34, 0.28]
gravity: 9.80665
nominal_rotor_speed: 167.55160819145564
base: {A_x: -0.18, A_y: -0.43, A_z: -0.49, B_x: -12.78, B_y: -10.12, B_z: -8.16, C_1: 33.04,
  C_2: -33.32, C_3: 70.54, C_4: -42.15, D_0: -0.54, D_1: 0.0, D_2: 0.0, D_3: 0.0,
  D_4: 0.0, E_x: 0.3333333333333333, E_y: 0.2941176470588236, E_z: -0.5714285714285715}
rotor: {radius: 0.8, solidity: 0.05, lift_slope: 5.7, profile_drag: 0.006, air_density: 1.225,
  collective_range_deg: 12.0, hub_height: 0.25}
translational_lift: {enabled: true, inflow_time_constant: 0.05}
rotor_speed: {enabled: true, rotor_inertia: 0.1, max_power: 1500.0, governor_kp: 0.6,
  governor_ki: 1.6, engine_on: true}
flapping: {enabled: true, time_constant: 0.05, hub_stiffness: 40.0}
torque: {enabled: true, tail_arm: 0.9, tail_height: 0.1, tail_radius: 0.13}
quadratic_drag:
  enabled: true
  drag_area: [0.03, 0.1, 0.15]
  replace_linear: true
wind:
  enabled: true
  steady: [0.0, 0.0, 0.0]
  turbulence_std: [0.3, 0.3, 0.15]
  turbulence_time_constant: 2.0
ground_effect: {enabled: true, full_below_diameters: 1.0, none_above_diameters: 2.0,
  min_height_radii: 0.5}
payload: {enabled: false, mass_rate: 0.0, min_mass: 1.0}
cg_offset:
  enabled: true
  offset: [0.01, 0.005, 0.0]
cyclic_cross_coupling: {enabled: true, phase_deg: 8.0}
actuator_lag: {enabled: true, time_constant: 0.03}
sensors: {enabled: true, pos_std: 0.07, vel_std: 0.05, att_std_deg: 0.4, rate_std: 0.015,
  rotor_speed_std: 1.0, pos_time: 1.0, vel_time: 0.3, att_time: 0.5, rate_time: 0.0,
  rotor_speed_time: 0.0}
ground: {crash_vertical_speed: 1.5, crash_tilt_deg: 30.0, friction: 0.6, level_time_constant: 0.05}
