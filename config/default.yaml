# slamcal config: every key with its default. Paths are relative to this file.
# Sections robot, extrinsic_guess, floor and topics describe the robot and the
# session; the rest tune slamcal. docs/interface.md ("Config") explains each.
# A key not listed here is an error (exit status 2).

robot:
  urdf: null                   # the robot's URDF; null: two plain trajectories (/mount/pose), calibrate only
  mount_frame: mount           # the URDF link the device is strapped to (a head link, a mast)
  footprint_frame: footprint   # the URDF frame on the floor under the robot, z up
  standing_pose: {}            # {joint: value} for joints that /joint_states does not report [rad, m]

extrinsic_guess: null          # optional starting guess of X = mount_T_device, for example:
#  translation: [0.1, 0.0, 0.1]     # m, the device origin in mount axes
#  rotation_xyzw: [0, 0, 0, 1]

floor: null                    # optional floor plane n . p + d = 0 in map (else the /floor topic), e.g.:
#  normal: [0, 1, 0]                # unit, pointing up (a HoloLens map is y-up)
#  offset: 1.2                      # d [m]

topics:
  device_pose: /device/pose    # geometry_msgs/msg/PoseStamped, T_map_device
  joint_states: /joint_states  # sensor_msgs/msg/JointState
  odom: /odom                  # nav_msgs/msg/Odometry, T_odom_footprint (absent: the base did not move)
  floor: /floor                # shape_msgs/msg/Plane, the floor in map
  mount_pose: /mount/pose      # geometry_msgs/msg/PoseStamped, T_odom_mount (no-URDF sessions)

noise:                         # 1-sigma input noise
  device_translation: 0.001    # m, per SLAM pose
  device_rotation: 0.0005      # rad, per SLAM pose
  joint_position: 0.0005       # rad (m for prismatic joints), per encoder reading
  odom_translation: 0.002      # m, per relative odometry motion
  odom_rotation: 0.002         # rad, per relative odometry motion
  odom_distance_drift: 0.02    # fraction of the distance driven: wheel odometry's scale error, 1 sigma (how far
                               #   odometry alone may carry the robot off while the device is lost)
  odom_turn_drift: 0.03        # fraction of the angle turned: likewise for turning
  floor_distance: 0.005        # m, footprint origin to the floor plane
  floor_angle: 0.005           # rad, footprint z axis to the floor normal
  motion_drift: 0.0            # fraction of a motion's length and angle added as 1 sigma (tracking drift, VIO)
  robust_k: 3.0                # Huber threshold, in sigmas: one bad pair cannot drag the answer

drift:                         # random walk of the attachment offset (strap slip)
  rotation_rate: 0.002         # rad / sqrt(s)
  translation_rate: 0.0002     # m / sqrt(s)

calibration:                   # offline calibration (slamcal calibrate)
  min_rotation: 0.1            # rad: a rotation motion pair turns at least this much
  min_translation: 0.15        # m: a translation motion pair moves at least this far
  max_pairs: 400               # motion pairs kept (spread evenly over the session)
  max_iterations: 50           # Levenberg-Marquardt iterations

validation:                    # checks at the input boundary (sessions and Zenoh)
  quaternion_tolerance: 0.01   # | |q| - 1 | up to this: normalised; beyond: rejected
  max_gap: 0.5                 # s: a longer silence on a stream is reported as a gap
  jump_speed: 3.0              # m/s: faster device motion is a SLAM relocalization jump
  jump_angular_speed: 10.0     # rad/s: likewise for rotation

time:                          # clock offset and joint-state latency (estimator/timing/)
  estimate: true               # calibrate searches both (written to calib.yaml); false: the two values below as given
  offset: 0.0                  # s, device clock minus robot clock (a robot stamp u is device time u + offset);
                               #   used until calibrated, and kept when the motion cannot tell
  joint_latency: 0.0           # s, joint states lag the real joints (a state stamped u shows robot time u - latency)
  max_offset: 7200.0           # s: the coarse search (rotation-speed correlation) covers +-this
  max_joint_latency: 1.0       # s: with no base motion to tell them apart, a larger joint shift is a clock offset
  max_std: 0.02                # s: an estimate less certain than this is not used (the values above stay)
  min_correlation: 0.3         # normalised correlation of rotation speeds below this: no evidence, nothing changed
  online: true                 # the daemon re-estimates offset and latency as they drift (estimator/timing/online.py)
  online_window: 30.0          # s of recent motion per online refinement
  online_interval: 10.0        # s (device time) between online refinements
  offset_walk: 0.0001          # s/sqrt(s): how fast the clock offset may wander (random walk; 1e-4: 6 ms in an hour)
  latency_walk: 0.0001         # s/sqrt(s): likewise for the joint latency

daemon:                        # slamcal run
  prefix: slamcal              # Zenoh key prefix (e.g. robots/pepper1)
  keyframe_interval: 0.5       # s between keyframes in the graph
  lag: 30.0                    # s of keyframes kept by the fixed-lag smoother
  state_file: ""               # empty: <prefix, / as _>.state.yaml in the working folder
  state_period: 10.0           # s between state saves (also saved on SIGTERM / SIGINT)
  status_period: 1.0           # s between <prefix>/status messages
  hold_back: 0.0               # s: a device pose waits up to this for the joint states of its corrected time
                               #   (a positive joint_latency: they arrive late); 0: answer at once (latest held)

zenoh:
  mode: peer                   # peer (no router needed on one machine) or client
  connect: []                  # endpoints to connect to, e.g. tcp/127.0.0.1:7447 (--connect adds)
  listen: []                   # endpoints to listen on (--listen adds)
  multicast_scouting: true     # find peers on the LAN by multicast
  config_file: null            # a Zenoh JSON5 config (TLS, authentication, access control...) loaded first, the
                               #   keys above on top (a mode or scouting other than the default, endpoints added);
                               #   relative to this file; --zenoh-config overrides it. Its contents are never logged

nav:                           # the navigation outputs (<prefix>/tf, <prefix>/pose)
  map_frame: map               # the navigation map frame's name (z up, the floor at z = 0); the device's own map is
                               #   told apart from it by role, not by name (it may be called map too)
  transform_tolerance: 0.5     # s: map -> odom is stamped this far after the time it holds for (as AMCL does)
  tf_rate: 20.0                # Hz: map -> odom re-sent this often, whether or not a device pose came
  publish_odom: false          # also publish odom -> footprint from the device (for unusable wheel odometry)

ros:                           # ROS 2 on Zenoh
  profile: slamcal             # slamcal (<prefix>/... keys), bridge (zenoh-bridge-ros2dds keys) or rmw_zenoh
                               #   (ROS 2's Zenoh middleware: its keys, liveliness tokens and attachments);
                               #   --ros-profile overrides it
  namespace: ""                # ROS namespace of slamcal's topics and of its node `slamcal` (bridge, rmw_zenoh)
  domain_id: 0                 # ROS_DOMAIN_ID (rmw_zenoh), 0 to 232
  topics:                      # the ROS topic of each stream, under the namespace (bridge, rmw_zenoh)
    device_pose: /device/pose          # in: geometry_msgs/msg/PoseStamped
    joint_states: /joint_states        # in: sensor_msgs/msg/JointState
    odom: /odom                        # in: nav_msgs/msg/Odometry
    floor: /floor                      # in: shape_msgs/msg/Plane
    initialpose: /initialpose          # in: geometry_msgs/msg/PoseWithCovarianceStamped
    device_points: /device/points      # in: sensor_msgs/msg/PointCloud2
    footprint_pose: /footprint/pose    # out: geometry_msgs/msg/PoseWithCovarianceStamped
    pose: /pose                        # out: geometry_msgs/msg/PoseWithCovarianceStamped, transient local
    tf: /tf                            # out: tf2_msgs/msg/TFMessage
    map: /map                          # out: nav_msgs/msg/OccupancyGrid, transient local
    calibration: /slamcal/calibration  # out: geometry_msgs/msg/PoseWithCovarianceStamped, transient local
    status: /slamcal/status            # out: std_msgs/msg/String (the status JSON)

capture:                       # guided capture (slamcal capture)
  target:                      # stop when every parameter's 1 sigma is at most this
    translation: 0.001         # m (tx ty tz)
    rotation: 0.001            # rad (rx ry rz)
  joints: null                 # joints it may ask to move; null: every joint on the footprint-mount chain ([]: none)
  base: true                   # it may ask the base to turn in place and drive (the robot publishes /odom)
  max_amplitude: 1.0           # rad (m for prismatic joints): a joint sweeps at most this far from standing
  turn_angle: 1.5708           # rad: one base turn in place
  drive_distance: 1.0          # m: one straight drive
  update_interval: 1.0         # s of data between guidance updates
  update_samples: 250          # device poses an update looks at (a subsample: an update costs little)
  max_duration: 300.0          # s of data: then it stops and says what was not reached (exit 3)

verify:                        # slamcal verify
  tolerance:
    circle_radius: 0.005       # m: the footprint's circle radius during a turn in place (0 for a right X)
    closure: 0.02              # m: the footprint's closure error of a closed drive
    residual_ratio: 3.0        # hand-eye residuals (RMS, whitened) over the noise the calibration claims
