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


def short_text(text: str, limit: int = 120) -> str:
    """``text`` in one line of at most ``limit`` characters: what an error quotes of a client's input (it may be
    megabytes, or span lines) or of a library's message about it."""
    text = text.replace("\r", " ").replace("\n", " ")
    return text if len(text) <= limit else text[:limit - 3] + "..."


def short_repr(value: object, limit: int = 60) -> str:
    """How an error shows a value it did not expect: ``short_text`` of its repr; an array by its dtype and shape."""
    dtype, shape = getattr(value, "dtype", None), getattr(value, "shape", None)
    if dtype is not None and isinstance(shape, tuple):  # numpy arrays and scalars, without importing numpy
        return f"{type(value).__name__} {dtype} {shape}"
    return short_text(repr(value), limit)
