"""Recording framesets, commands and agent state to MCAP (ROS 2 profile), crash-safe.

See ``docs/recording.md`` for the file layout and the guarantees.
"""

from server.recording.manager import AlreadyRecording, NotRecording, RecordingError, RecordingManager

__all__ = ["RecordingManager", "RecordingError", "AlreadyRecording", "NotRecording"]
