"""Bad input to a command: a plain line (`inclet.shared.errors.plain_error`) and exit status 2, before anything is
created."""

EXIT_USAGE = 2


class UsageError(ValueError):
    """What is wrong with a command's input, said in a line or two."""
