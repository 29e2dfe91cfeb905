"""The simulated cell: a depth camera (and later the robot and parts) for closed-loop tests."""
