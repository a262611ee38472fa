# A Universal Robots UR5 arm (the real URDF, BSD-3-Clause: ur5_SOURCE.txt) with the SLAM device on its
# tool flange, standing on the floor (or a table: base_link is its footprint, z up). Frames: base_link,
# tool0 (the flange's tool frame) 0.61 m up and 0.39 m forward in the standing pose below, where
# wrist_2_joint turns the tool about the vertical and wrist_3_joint about a horizontal axis.
robot:
  urdf: ur5.urdf
  mount_frame: tool0
  footprint_frame: base_link
  standing_pose:             # upper arm up, forearm forward, the wrist level [rad]
    shoulder_pan_joint: 0.0
    shoulder_lift_joint: -1.5708
    elbow_joint: 1.5708
    wrist_1_joint: -3.1416
    wrist_2_joint: 0.0
    wrist_3_joint: 0.0
extrinsic_guess:             # the device 6 cm out along the tool's z axis, axes as the tool's
  translation: [0.0, 0.0, 0.06]
  rotation_xyzw: [0, 0, 0, 1]
capture:                     # guided capture turns the wrist; the arm's base does not drive
  joints: [wrist_2_joint, wrist_3_joint]
  base: false
