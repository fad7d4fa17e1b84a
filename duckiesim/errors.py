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


def caused_by_interrupt(error: BaseException) -> bool:
    """True if a signal's KeyboardInterrupt is in ``error``'s chain (a C extension interrupted while
    it imports raises ImportError "from" it): such an error is an interrupt, not a fault."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return True
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return False
