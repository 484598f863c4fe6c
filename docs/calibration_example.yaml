# Camera extrinsics for `activevla calibration FILE` (activevla_ros/calibration.py):
# world_T_<cam>_color_optical_frame of each camera. These are the sim_bridge rig's cameras
# (RLBench-like); replace them with your hand-eye calibration (e.g. easy_handeye2).
frame_id: world
cameras:
  front:
    translation: [1.4500, 0.0000, 0.7500]
    rotation: [0.627189, 0.627189, -0.326549, -0.326549]   # x y z w
  left_shoulder:
    translation: [0.1000, 0.7000, 0.9000]
    rotation: [-0.262409, 0.893454, -0.349757, 0.102724]   # x y z w
  right_shoulder:
    translation: [0.1000, -0.7000, 0.9000]
    rotation: [0.893454, -0.262409, 0.102724, -0.349757]   # x y z w
  overhead:
    translation: [0.5000, 0.0000, 1.3500]
    rotation: [0.707107, -0.707107, 0.000000, -0.000000]   # x y z w
