# slamcal's test rover (rover.urdf): differential drive, a 0.6 m mast, a pan-tilt head.
# Frames: base_footprint on the floor (z up), pan_tilt_head after `pan` (about z) and
# `tilt` (about y), 0.85 m above the footprint. The wheels are continuous joints
# (wheel_left_joint, wheel_right_joint, radius 0.10 m, 0.44 m apart), not on the chain.
robot:
  urdf: rover.urdf
  mount_frame: pan_tilt_head
  footprint_frame: base_footprint
  standing_pose: {}
extrinsic_guess:             # a HoloLens strapped to the front of the head: x right, y up, z backward
  translation: [0.09, 0.0, 0.10]    # m, in pan_tilt_head axes
  rotation_xyzw: [0.5, -0.5, -0.5, 0.5]
