"""Typed errors: the library raises these, only the CLI turns them into messages and exit codes."""


class MapfuseError(Exception):
    """Base class of every error mapfuse raises on purpose."""

    exit_code = 2


class InputError(MapfuseError):
    """The caller's data or arguments are unusable (empty cloud, wrong shapes, bad config)."""


class FileFormatError(InputError):
    """A file cannot be read or written in the requested format (names the file and line)."""


class RegistrationError(MapfuseError):
    """A registration could not produce a trustworthy transform."""

    exit_code = 3


class DegenerateGeometryError(RegistrationError):
    """The geometry does not constrain all degrees of freedom (a plane, a line)."""


class AssociationError(InputError):
    """Two trajectories cannot be associated (no time overlap, too few matches)."""
