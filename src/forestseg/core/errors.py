"""Exception tree. The CLI turns every ForestsegError into one line on stderr and exit code 2."""


class ForestsegError(Exception):
    """Root of every error forestseg raises on purpose (bad input, bad parameters)."""


class InvalidParameterError(ForestsegError, ValueError):
    """A parameter is out of range or of the wrong type."""


class InputError(ForestsegError):
    """An input file cannot be used: unreadable, empty, NaN coordinates..."""


class EmptyCloudError(InputError):
    """A cloud has no points (or too few for the step)."""


class MissingDimensionError(ForestsegError, KeyError):
    """A named field is not in the cloud."""

    def __str__(self):  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class NoGroundError(ForestsegError):
    """A step needs ground points and there are none."""
