"""The package's own exception types: errors a user can cause, reported as one line."""


class DuckiesimError(Exception):
    """A user's mistake (bad file, bad value). The CLI prints it as one line and exits 2."""


class RobotDescriptionError(DuckiesimError):
    """The xacro/URDF cannot be expanded or lacks what duckiesim needs."""


class WorldError(DuckiesimError):
    """The world file is missing, not MJCF, or cannot host the robot."""


class MapError(DuckiesimError):
    """A ROS map (yaml + image) cannot be loaded or written."""


class ConfigError(DuckiesimError):
    """A configuration or scenario file has an unknown key or a bad value."""
