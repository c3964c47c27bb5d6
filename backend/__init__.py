"""tlfd: the Transparent LfD Console backend."""

__version__ = "0.1.0"
