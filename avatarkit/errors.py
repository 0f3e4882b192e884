"""The one exception type that the command line reports as a single line."""


class AvatarkitError(ValueError):
    """Bad input from the user: a file, a key or a setting that is not what was expected.

    The message names the offending file or key and says what was expected; the command
    line prints it on one line and exits non-zero.
    """
