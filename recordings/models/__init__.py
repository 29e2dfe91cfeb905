"""Robot and camera models: camera intrinsics, the robot model and its kinematics, joint trajectories."""
