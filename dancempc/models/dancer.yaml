# Parameters of models/dancer.urdf that a URDF cannot carry (springs, dampers, which joint is
# which axis), and the reasoning behind every number in the URDF.
#
# The robot: a 1.6 m wheeled dance partner. Lower body (wheels, motors, batteries, skirt) up to
# the waist at 0.75 m; upper body (chest, shoulders, arms in dance hold, head) from 0.75 m to
# 1.6 m on a spring-damped gimbal at the waist. The person holds the robot at 1.20 m, about the
# height of a leader's hands in a ballroom closed hold.
#
# Effective per-axis values (what tests/test_model.py and the MPC read from the model's own
# CRBA and centre of mass, DancerModel.torso_parameters()):
#   roll/pitch: I ~ 3.20 kg m^2 about the waist, m g l = 20 kg * 9.81 * 0.35 m ~ 68.7 N m/rad,
#               K - m g l ~ 531 N m/rad -> 2.05 Hz, damping ratio ~ 0.49
#   twist:      I = 0.60 kg m^2, K = 80 N m/rad -> 1.84 Hz, damping ratio ~ 0.43
# These match the defaults of the fast linear plant (config.plant.linear), so an experiment
# behaves alike on both plants.

joints:
  roll: waist_roll     # revolute about body x, first in the chain
  pitch: waist_pitch   # revolute about y (after roll)
  twist: waist_twist   # revolute about the torso's own z (last: the torso turns on its axis)

frames:
  imu: imu             # IMU on the torso disk, axes aligned with the torso
  handle: handle       # where the person's force acts (force given in the base's frame)

# Torsion springs at the waist [N m/rad], per axis roll, pitch, twist. Roll/pitch: stiff enough
# that a firm 60 N push at the handle (27 N m) tilts the torso by ~3 deg, which the IMU resolves
# easily above its noise, while the torso never tips (K > m g l by a factor of ~9). Twist: a
# softer elastomer coupling; a 5 N m twist of the hands turns the torso by ~3.6 deg.
stiffness_nm_per_rad: [600.0, 600.0, 80.0]

# Viscous dampers [N m s/rad]: a damping ratio near 0.45-0.5 on every axis, so a released push
# settles in about one oscillation (~0.5 s) without the sluggishness that would hide the person's
# intention from the IMU.
damping_nms_per_rad: [40.0, 40.0, 6.0]

# Standard gravity [m/s^2] (the same value as the linear plant).
gravity_mps2: 9.80665

# What the URDF holds. DancerModel checks these against the loaded URDF and refuses a mismatch,
# so the reasoning written here can never silently drift from the model that runs.
urdf_check:
  # Lower body: 3 omni wheels with hub motors (3 x 3.5 kg), chassis and skirt (12 kg), LiFePO4
  # battery 48 V 30 Ah (12 kg), electronics (2.5 kg): 35 kg, CoM 0.20 m up (battery low).
  # Its inertia does not affect the torso: the base is velocity-controlled through stiff wheels.
  base_mass_kg: 35.0
  # Waist joint height above the floor: a person's hip height for a 1.6 m figure.
  waist_height_m: 0.75
  # Two aluminium gimbal rings (0.4 kg each, CoM on the joint, so no gravity moment).
  ring_mass_kg: [0.4, 0.4]
  # Upper body: aluminium frame and shell (8 kg), shoulder and arm structure held in dance hold
  # (7 kg), head with display (2.2 kg), IMU/electronics (2 kg): 19.2 kg. Its CoM 0.365 m above
  # the waist (chest height), so the whole sprung mass (torso + rings, 20 kg) has l = 0.35 m.
  torso_mass_kg: 19.2
  torso_com_height_m: 0.3646
  # Inertia about its own CoM [kg m^2]: roll/pitch ~ a 0.55 m tall, 0.2 m radius shell
  # (m (3 r^2 + h^2) / 12 = 0.67); twist 0.60 because the arms in hold reach 0.35 m forward
  # and sideways (a plain cylinder would give 0.38). With the parallel-axis term 19.2 * 0.3646^2
  # = 2.55, the roll/pitch inertia about the waist is 3.2 kg m^2.
  torso_inertia_com_kgm2: [0.64, 0.64, 0.60]
  # IMU on the torso disk at sternum height, 0.30 m above the waist.
  imu_height_m: 0.30
  # Handle on the torso axis 0.45 m above the waist (1.20 m above the floor).
  handle_height_m: 0.45
