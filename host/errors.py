"""The one error style of the project: a single line naming the problem."""


class UserError(Exception):
    """Bad input from a user (config, CLI, file, frame): printed as one line, never a traceback."""


class ConfigError(UserError, ValueError):
    """A configuration field is missing or wrong; the message starts with the field's dotted name."""
