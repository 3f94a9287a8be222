"""User-facing errors.

Anything a user can cause (bad files, bad arguments, bad tensors) raises ``InputError``
(a ``ValueError``) with one line that names the input and what was expected. The CLI prints
such errors as one line on stderr and exits with status 2.
"""


class InputError(ValueError):
    """Bad user input: the message names the offending file/argument and what was expected."""
