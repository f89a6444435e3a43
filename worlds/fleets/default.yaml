# The bundled robot types. Units are in the field names; docs/worlds.md explains each field.
# Battery capacities are sized for one patrol mission (a few minutes of driving), so that the
# mission is battery-limited as in the paper, with a reserve for what varies from mission to
# mission (docs/assurance.md, "The packs": 4 and 5 Wh, sized on single-robot means, left Map B
# no allocation with more than 0.3 points of margin once that variation was bounded).
robot_types:
  runner:
    urdf: runner.urdf
    mass_kg: 11.4              # chassis 10 kg + 2 wheels 0.6 kg + 2 casters 0.1 kg (URDF)
    wheel_radius_m: 0.10
    wheel_separation_m: 0.44
    footprint_radius_m: 0.34   # wheel spheres reach 0.32 m sideways
    max_speed_mps: 0.8
    max_wheel_torque_nm: 4.0
    rolling_friction_m: 0.01
    wheel_joint_damping_nms: 0.01
    battery_capacity_wh: 4.5
    motor_efficiency: 0.8
    idle_power_w: 20.0
    inspection_power_w: 30.0
    shielding_factor: 1.0
    damage_dose_gy: 10.0
    noise:                     # disturbances per mission and per control step (docs/physics.md, "Noise")
      rolling_resistance_spread: 0.1     # floor dust, tyre wear and pressure
      battery_capacity_spread: 0.02      # state of health, temperature, charge at undocking
      wheel_speed_noise: 0.02            # the velocity loop tracks its command within 2 %
      localisation_noise_m: 0.03         # the pose the controller sees: 3 cm, 1 degree,
      localisation_noise_rad: 0.02
      localisation_time_constant_s: 2.0  # drifting slowly, not jumping
      start_pose_jitter_m: 0.05          # docking precision
      start_yaw_jitter_rad: 0.05
  scutum:
    urdf: scutum.urdf
    mass_kg: 31.8              # lead-lined chassis 30 kg + 2 wheels 0.8 kg + 2 casters 0.1 kg
    wheel_radius_m: 0.11
    wheel_separation_m: 0.50
    footprint_radius_m: 0.38
    max_speed_mps: 0.6
    max_wheel_torque_nm: 8.0
    rolling_friction_m: 0.01
    wheel_joint_damping_nms: 0.01
    battery_capacity_wh: 6.0   # heavier: a larger pack, but more % per metre than a Runner
    motor_efficiency: 0.8
    idle_power_w: 20.0
    inspection_power_w: 30.0
    shielding_factor: 0.1      # the shield lets a tenth of the dose rate through
    damage_dose_gy: 10.0
    noise:                     # disturbances per mission and per control step (docs/physics.md, "Noise")
      rolling_resistance_spread: 0.1     # floor dust, tyre wear and pressure
      battery_capacity_spread: 0.02      # state of health, temperature, charge at undocking
      wheel_speed_noise: 0.02            # the velocity loop tracks its command within 2 %
      localisation_noise_m: 0.03         # the pose the controller sees: 3 cm, 1 degree,
      localisation_noise_rad: 0.02
      localisation_time_constant_s: 2.0  # drifting slowly, not jumping
      start_pose_jitter_m: 0.05          # docking precision
      start_yaw_jitter_rad: 0.05
