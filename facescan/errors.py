"""The one exception type a user of facescan sees, and why there is only one.

Every check at a public boundary (a file, a command-line argument, a device
reply) raises `FacescanError` or a subclass, with a message that says what was
wrong, what was expected and what to do. The command line prints the message
and exits with status 2 instead of a traceback. `FacescanError` subclasses
`ValueError` so library callers may catch either.
"""


class FacescanError(ValueError):
    """Bad input or a failed precondition, explained for the person who can fix it."""


class DataNotFoundError(FacescanError, FileNotFoundError):
    """A data file facescan needs is missing; the message names the setting that points to it."""
