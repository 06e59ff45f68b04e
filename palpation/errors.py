"""The CLI's error convention: exit 2 for bad input, exit 1 for a failed run."""


class BadInput(Exception):
    """Bad usage, config, file or value; the message says what, where and how to fix it. Exit 2."""

    exit_code = 2


class RunFailed(Exception):
    """A run that failed or was interrupted; data kept, resumable. Exit 1."""

    exit_code = 1
