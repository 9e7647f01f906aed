"""One exception type for every user-facing configuration or file problem."""


class D2BCError(Exception):
    """A problem the user can fix: the message names the file, field or value and what was expected."""
