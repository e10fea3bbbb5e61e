"""The one exception users see for bad input."""


class InputError(ValueError):
    """Bad user input: the message is one line naming the file or flag and what is wrong."""


class HJMWarning(UserWarning):
    """Something the user should know that does not stop the run (one line)."""
