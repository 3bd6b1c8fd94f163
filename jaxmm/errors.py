"""The one exception type raised for bad user input at the Python/CLI boundary."""


class InputError(ValueError):
    """Bad input: the message names the offending key or value and what was expected.

    The CLI turns it into a one-line message and exit code 2. It is never raised
    inside compiled code (there, problems are diagnostic codes).
    """
