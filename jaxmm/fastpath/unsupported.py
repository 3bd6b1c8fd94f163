"""The one error of the generated path, in a module of its own: what catches it (:mod:`jaxmm.fields`, falling
back to the autodiff reference) need not import SymPy, which only a derivation uses."""


class Unsupported(NotImplementedError):
    """A primitive (or use of one) the symbolic evaluator cannot express in closed form."""
