"""The one error style of the project: a single line naming the problem."""
import sys
import warnings


class UserError(Exception):
    """Bad input from a user (config, CLI, file, frame): printed as one line, never a traceback."""


class ConfigError(UserError, ValueError):
    """A configuration field is missing or wrong; the message starts with the field's dotted name."""


class InputWarning(UserWarning):
    """A legal value that is almost certainly a mistake; the message starts with the field's name."""


def warn(message: str) -> None:
    """One line on stderr (through ``warnings``, so tests can catch it and callers silence it)."""
    warnings.warn(message, InputWarning, stacklevel=2)


def one_line_warnings(prog: str) -> None:
    """CLI mains: print InputWarnings as ``prog: warning: ...`` (one line, no source location)."""
    previous = warnings.showwarning
    if getattr(previous, "uprise_prog", None) == prog:     # installed already (main() called again)
        return

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, InputWarning):
            print(f"{prog}: warning: {message}", file=file or sys.stderr)
        else:
            previous(message, category, filename, lineno, file, line)

    show.uprise_prog = prog
    warnings.showwarning = show
    warnings.simplefilter("default", InputWarning)
