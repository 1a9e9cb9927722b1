"""steerlab robot agent: runs on the robot, streams RGB-D framesets, applies safe commands."""

__version__ = "0.1.0"
