"""Domain exceptions.  Context is kept as public attributes; the command line
turns them into one line naming the bad value and what would be valid."""

from __future__ import annotations

import contextlib
from typing import Iterator


class GdmError(Exception):
    """Base class of gdm-edge errors."""


class ConfigError(GdmError, ValueError):
    """A bad configuration or input value (exit code 2 at the command line)."""

    def __init__(self, name: str, value: object, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"invalid {name} {value!r}: expected {allowed}")

    def __reduce__(self):  # pickled back from a worker process (gdm-experiment's pool, Ray) with its message
        return type(self), (self.name, self.value, self.allowed)


class InputFileError(GdmError):
    """A file that is missing, unreadable or not what it claims (exit code 2)."""

    def __init__(self, path: object, reason: str):
        self.path = path
        self.reason = reason
        super().__init__(f"{path}: {reason}")

    def __reduce__(self):
        return type(self), (self.path, self.reason)


class ModelMismatchError(GdmError):
    """A model whose metadata or input does not match the runtime (exit code 2).  ``path`` is the model
    file: a user with several models is told which one; the checks of the metadata alone (``validate_meta``)
    do not know it, and their callers add it (``of``, ``naming``)."""

    def __init__(self, field: str, expected: object, found: object, path: object = None):
        self.field = field
        self.expected = expected
        self.found = found
        self.path = path
        self.reason = f"model {field} mismatch: runtime expects {expected!r}, model has {found!r}"
        super().__init__(self.reason if path is None else f"{path}: {self.reason}")

    def of(self, path: object) -> "ModelMismatchError":
        """The same mismatch, naming the model file ``path``."""
        return type(self)(self.field, self.expected, self.found, path)

    def __reduce__(self):
        return type(self), (self.field, self.expected, self.found, self.path)


@contextlib.contextmanager
def naming(path: object) -> Iterator[None]:
    """A ModelMismatchError raised inside names the model file ``path`` (one naming a file already is
    left as it is)."""
    try:
        yield
    except ModelMismatchError as e:
        if e.path is not None:
            raise
        raise e.of(path) from e


class BusyError(GdmError):
    """An output directory another running command writes to, or a port another process listens on
    (exit code 2). With ``pid``, the line says to wait for it or kill it; ``hint`` says what to do instead."""

    def __init__(self, path: object, holder: str, pid: int | None = None, hint: str | None = None):
        self.path = path
        self.holder = holder
        self.pid = pid
        self.hint = hint
        how = f"; {hint}" if hint else f"; wait for it to finish, or stop it with `kill {pid}`" if pid else ""
        super().__init__(f"{path} is in use by {holder}{how}")

    def __reduce__(self):
        return type(self), (self.path, self.holder, self.pid, self.hint)
