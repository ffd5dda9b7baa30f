"""Exception types shared by the package.

Every error raised on bad input names the offending value and says what to do about it; these classes
only let callers catch the project's own errors without catching unrelated ones.
"""


class RobomutualError(Exception):
    """Base class of the errors this package raises on purpose."""


class InputError(RobomutualError, ValueError):
    """An input has the wrong shape, dtype, range or content."""


class IncompatibleError(RobomutualError, ValueError):
    """Two artefacts that must belong together do not (another encoder, another dimension)."""
