"""Typed exceptions for mistakes a user can fix. Library code raises these; only the CLIs turn them
into a one-line message and an exit code."""


class UserError(Exception):
    """A problem with the user's input (file, configuration, arguments). The message is one line that
    names the file or option and says what is wrong."""

    exit_code = 2


class ConfigError(UserError, ValueError):
    """Invalid configuration: unknown key, wrong type, out-of-range value, inconsistent settings."""


class InputFileError(UserError):
    """An input file that is missing, unreadable, of the wrong kind or lacking required content."""


class OutOfSpaceError(UserError):
    """The disk filled up while writing: the message names the stage, the path and the free space. What
    was finished is kept; a rerun after freeing space resumes."""

    exit_code = 4
