"""The one error type that the CLI turns into exit code 2 and a single line."""

from __future__ import annotations


class InputError(Exception):
    """Bad input: names the file, the field (or line) and what was expected.

    ``str(err)`` is the one line the user sees, e.g.
    ``robot.csv: line 7, column qw: expected a number, got 'abc'``.
    """

    def __init__(self, file: str, field: str, expected: str, got: object = None):
        self.file = str(file)
        self.field = str(field)
        self.expected = str(expected)
        self.got = got
        msg = f"{self.file}: {self.field}: expected {self.expected}"
        if isinstance(got, Finding):
            msg += f", but {got}"  # the engine's own diagnosis, shown whole
        elif got is not None:
            text = repr(got) if isinstance(got, str) else str(got)
            if len(text) > 80:
                text = text[:77] + "..."
            msg += f", got {text}"
        super().__init__(msg)


class Shown:
    """A ``got`` text shown as it is: not quoted as a piece of the user's data would be."""

    def __init__(self, text: str):
        self.text = text

    def __str__(self) -> str:
        return self.text

    __repr__ = __str__


class Finding(str):
    """A diagnosis of the engine's (not a quoted piece of the user's data): InputError shows it
    whole and unquoted."""
