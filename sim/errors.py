"""The one exception that means bad input: the command line reports it in one line, exit 2."""


class UsageError(Exception):
    """Bad input from the user: reported as one line and exit status 2."""
