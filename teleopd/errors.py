"""The exception tree of teleopd (design.md: errors.py).

Every error message names its source (file, key path, device, register) and the fix.
"""

from __future__ import annotations


class TeleopdError(Exception):
    """Base of every error teleopd raises on purpose."""


class ConfigError(TeleopdError):
    """Bad configuration: the message names the file, the key path, what was found and what is expected.

    ``problems`` holds every problem found in one load, so a user fixes them all in one pass.
    """

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("\n".join(self.problems))

    def __reduce__(self) -> tuple[type[ConfigError], tuple[list[str]]]:
        # Rebuilt from its problems, not from the joined message (Exception's default), so that one
        # crossing a process boundary (a process pool, a sweep's worker) keeps its text: the default
        # passed the message string as ``problems`` and the list() of it made one problem per character.
        return (ConfigError, (self.problems,))


class DriverError(TeleopdError):
    """A device driver failed."""


class DriverInitError(DriverError):
    """A device could not be brought up (missing, wrong model, wrong port)."""


class DriverIOError(DriverError):
    """A read or write on a running device failed."""


class DriverTimeoutError(DriverError):
    """A device did not answer in time."""
