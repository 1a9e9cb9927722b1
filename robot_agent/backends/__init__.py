"""Hardware backends for a real robot: RealSense camera, serial (Arduino) drive, ROS 2 bridge.

Each module registers itself with :mod:`robot_agent.hardware.base` when imported and
imports its optional dependency (pyrealsense2, pyserial, zenoh) only when a backend is
built, so a missing package disables just that backend. Importing this package does
nothing else.
"""
