# SoftBank Pepper 1.0 (the robot of the seed paper) wearing a HoloLens in front of its head.
# Frames: base_footprint on the floor (z up), Head after HeadYaw (about z) and HeadPitch
# (about y), whose origin is 0.99 m above the footprint. The legs (HipRoll, HipPitch,
# KneePitch) are on the footprint-Head chain too; Pepper reports them, else they stand at 0.
robot:
  urdf: pepper.urdf
  mount_frame: Head
  footprint_frame: base_footprint
  standing_pose:             # joints /joint_states may leave out [rad]
    HipRoll: 0.0
    HipPitch: 0.0
    KneePitch: 0.0
    LShoulderPitch: 1.5      # arms hanging down (not on the Head chain)
    RShoulderPitch: 1.5
extrinsic_guess:             # a HoloLens on the face: x right, y up, z back toward the wearer
  translation: [0.09, 0.0, 0.10]    # m, in Head axes: 9 cm forward, 10 cm up
  rotation_xyzw: [0.5, -0.5, -0.5, 0.5]   # device x = -Head y, device y = Head z, device z = -Head x
capture:                     # guided capture moves the head only (swinging the legs could topple it)
  joints: [HeadYaw, HeadPitch]
