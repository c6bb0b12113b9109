"""The one error type that command-line entry points report as a single line (exit 2)."""


class UserError(Exception):
    """Bad input or options: reported as one line, exit code 2."""
