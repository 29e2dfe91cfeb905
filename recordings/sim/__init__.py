"""The simulated cell: the robot, a simulated D415, the scenes, scripted trajectories and ground truth."""
