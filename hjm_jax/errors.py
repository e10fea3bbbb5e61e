"""The one exception users see for bad input, and the package's own warning class."""


class InputError(ValueError):
    """Bad user input: the message is one line naming the file or flag and what is wrong."""


class HJMWarning(UserWarning):
    """Warnings raised by hjm_jax itself (tests turn them into errors)."""
