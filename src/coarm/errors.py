"""The project's error types.

Every failure a user can cause (a bad file, a bad setting, a model file that is
not one) raises a :class:`CoarmError`; the command line prints its one-line
message and exits non-zero. Anything else escaping is a bug in coarm.
"""

from __future__ import annotations


class CoarmError(Exception):
    """Base class of every error coarm raises on purpose."""


class InputError(CoarmError, ValueError):
    """Bad input data, located as precisely as known.

    Parameters
    ----------
    message : str
        What is wrong, in words a person can act on.
    file : str, optional
        The file the data came from.
    line : int, optional
        Line number as an editor counts it (header = line 1).
    column : str, optional
        Column name.
    """

    def __init__(self, message, file=None, line=None, column=None):
        self.message = message
        self.file = None if file is None else str(file)
        self.line = line
        self.column = column
        super().__init__(self.__str__())

    def __str__(self):
        where = ""
        if self.file is not None:
            where = self.file
            if self.line is not None:
                where += f":{self.line}"
            where += ": "
        elif self.line is not None:
            where = f"line {self.line}: "
        if self.column is not None:
            where += f"column {self.column}: "
        return where + self.message

    def located(self, file=None, line=None, column=None):
        """A copy with missing location fields filled in."""
        return InputError(
            self.message,
            file=self.file if self.file is not None else file,
            line=self.line if self.line is not None else line,
            column=self.column if self.column is not None else column,
        )


class ModelFileError(CoarmError):
    """A model file that cannot be loaded: not a coarm model, damaged or inconsistent."""


class SettingsError(CoarmError, ValueError):
    """A setting with a value outside its allowed range."""
