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


def short_repr(value: object, limit: int = 60) -> str:
    """How an error shows a value it did not expect: one line of at most ``limit`` characters (a value a client
    sent may be megabytes, or an array whose repr spans lines); an array by its dtype and shape alone."""
    dtype, shape = getattr(value, "dtype", None), getattr(value, "shape", None)
    if dtype is not None and isinstance(shape, tuple):  # numpy arrays and scalars, without importing numpy
        return f"{type(value).__name__} {dtype} {shape}"
    text = repr(value).replace("\n", " ")
    return text if len(text) <= limit else text[:limit - 3] + "..."
