"""Driver interfaces for the camera and the robot, and their implementations.

Real drivers (``realsense``, ``abb``) import their hardware libraries only when constructed, so the
package works without the optional extras. The replay and simulated drivers live in
:mod:`cellscan.recordings.sim` and :mod:`cellscan.recordings.drivers.replay`.
"""
