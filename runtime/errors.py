"""The runtime's exception hierarchy.

Every error a user can cause derives from :class:`FoundlocError`. Its message is one line that names the
file, line or option at fault and says what to do; the CLI prints it without a traceback and exits 2.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from contextlib import contextmanager


class FoundlocError(Exception):
    """Base class of every user-facing error raised by ``runtime`` (and, through subclasses, ``mapbuild``)."""

    exit_code: int = 2

    def __init__(self, message: str, *, hint: str | None = None) -> None:
        self.message = message
        self.hint = hint
        super().__init__(f"{message} ({hint})" if hint else message)


class ConfigError(FoundlocError):
    """A configuration value (library code: the field's name) or command-line option (commands: the option,
    see :meth:`renamed`) is invalid. The message names it."""

    def __init__(self, option: str, problem: str, *, hint: str | None = None) -> None:
        self.option = option
        self.problem = problem
        super().__init__(f"{option}: {problem}", hint=hint)

    @staticmethod
    @contextmanager
    def renamed(options: Mapping[str, str]) -> Iterator[None]:
        """Re-raise a :class:`ConfigError` for a field in ``options`` under the option's name: how a command
        maps the library's field names (``k``) to its own options (``-k``). Fields a library names in
        backticks in the problem or hint (```camera```) are renamed too."""
        try:
            yield
        except ConfigError as exc:
            if exc.option not in options:
                raise

            def sub(text: str | None) -> str | None:
                for field, option in options.items():
                    text = text.replace(f"`{field}`", option) if text else text
                return text

            raise ConfigError(options[exc.option], sub(exc.problem) or "", hint=sub(exc.hint)) from exc


# --- map pack -----------------------------------------------------------------------------------------
class PackError(FoundlocError):
    """Something is wrong with a map pack."""


class PackNotFoundError(PackError):
    """The path does not exist or is not a map pack."""


class PackIncompleteError(PackError):
    """The pack was not finished (an interrupted build) or lacks a stage the caller needs."""


class PackVersionError(PackError):
    """The pack's ``schema_version`` is not one this runtime can read."""


class PackIntegrityError(PackError):
    """A manifest, table or array does not match its recorded hash, or the pack is internally inconsistent."""


# --- flight recordings ---------------------------------------------------------------------------------
class FlightFormatError(FoundlocError):
    """A flight recording file is missing or malformed. Names the file and, where known, the line."""

    def __init__(self, path: object, problem: str, *, line: int | None = None, hint: str | None = None):
        self.path = str(path)
        self.line = line
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {problem}", hint=hint)


# --- models / features ---------------------------------------------------------------------------------
class WeightsError(FoundlocError):
    """A model checkpoint cannot be loaded (missing file, wrong keys, unsafe format)."""


class ExtractorMismatchError(FoundlocError):
    """A query would be described with a different feature extractor than the pack's descriptors."""


class LocalizationError(FoundlocError):
    """The localization pipeline cannot run on the given inputs."""
