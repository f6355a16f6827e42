"""The one exception type for bad input.

Every user mistake (a malformed task file, an invalid four-bar, an option out of range) raises
:class:`InputError` with a message that names the field and says what would be valid. The command line
turns it into one line on stderr and exit status 2. Expected outcomes of a computation (not converged,
a defect found) are statuses in results, never exceptions.
"""

from __future__ import annotations


class InputError(ValueError):
    """Invalid input: ``field`` names what is wrong, the message says what would be valid."""

    def __init__(self, field: str, message: str) -> None:
        self.field = field
        super().__init__(f"{field}: {message}")
