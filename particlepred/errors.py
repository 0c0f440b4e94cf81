"""Exceptions raised on bad input.

Every error the user can cause carries a one-line message that names the thing (file, line,
track, map) and the problem, so the CLI can print it instead of a traceback.
"""


class ParticlepredError(Exception):
    """Base class of every error particlepred raises on purpose."""


class DataError(ParticlepredError, ValueError):
    """A recording, scene file or model artifact is malformed."""


class MapError(ParticlepredError, ValueError):
    """A Lanelet2 map is missing, unreadable or unusable."""


class OutputError(ParticlepredError, OSError):
    """An output (report, figure, artifact) cannot be written: a directory, a full disk, no
    permission. Also an :class:`OSError`, so code that caught the underlying error still does."""
