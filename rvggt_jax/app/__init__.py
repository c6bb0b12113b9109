"""The end-user tool: frame sources, exports and the reconstruct pipeline."""


class UserError(Exception):
    """Bad input or options: reported as one line, exit code 2."""
