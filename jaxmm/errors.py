"""The one exception type raised for bad user input at the Python/CLI boundary."""


class InputError(ValueError):
    """Bad input: the message names the offending key or value and what was expected.

    The CLI turns it into a one-line message and exit code 2. It is never raised
    inside compiled code (there, problems are diagnostic codes).
    """


class NumericsWarning(UserWarning):
    """A result that is numerically unresolved (RK4 met |lambda dt| beyond its stability bound) or non-finite.

    Issued once per :meth:`jaxmm.Simulator.run`, naming the rollouts and the step that would resolve them; the
    CLI prints it as ``jaxmm: warning: ...`` and records it in its output files.
    """
