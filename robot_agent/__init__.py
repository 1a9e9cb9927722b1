"""steerlab robot agent: runs on the robot, streams RGB-D framesets, applies safe commands."""

__version__ = "0.1.0"


def software_version() -> str:
    """The installed steerlab version, or this checkout's when it is not installed."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("steerlab")
    except PackageNotFoundError:
        return f"{__version__}+checkout"
