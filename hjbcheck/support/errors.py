"""The one error type for bad user input: the command line prints it in one line, exit status 2."""

from analytic.problem import ProblemError


class UserError(ProblemError):
    """Bad input from the user (a file, an option value, a config key): say what and what to do."""
