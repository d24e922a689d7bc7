"""The library's one exception type of its own.

`ArgumentError` is a ValueError raised for an argument outside what a constructor or function allows; its
message is one line naming the argument, the value and what is allowed. Anything else that goes wrong is a bug
and keeps its own exception type: a caller that builds objects from user input (the experiments' runner) reports
an `ArgumentError` as one line and every other exception with its traceback.
"""


class ArgumentError(ValueError):
    """An argument outside what is allowed: ``name=value: what is allowed`` (one line)."""
