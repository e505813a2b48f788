"""Replace a generated section of a Markdown file between BEGIN/END markers."""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path

from gdm_edge.cli import EXIT_USAGE, check_suffix, check_writable, seems_to_be
from gdm_edge.errors import GdmError, InputFileError


def check_report(path: str | Path, flag: str = "--report") -> None:
    """Before any work: ``path`` is a file ``replace_section`` may update, a Markdown file (``.md``) that
    can be written and, where it exists, is UTF-8 text; ConfigError or InputFileError (exit 2) naming
    ``flag`` if not. A section inserted into the experiment's TOML made it invalid, and a binary file was
    a UnicodeDecodeError at the end of the work."""
    path = Path(path)
    check_suffix(flag, path, [".md"], "a Markdown file")
    check_writable(path)
    if path.is_file():
        try:
            text: str | None = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            text = None
        except OSError as e:
            raise InputFileError(path, f"cannot be read ({e.strerror or e})") from e
        if text is None or "\0" in text:
            raise InputFileError(path, f"is not UTF-8 text (it seems to be {seems_to_be(path)}); pass another {flag}")


def check_script_report(prog: str, path: str | Path, flag: str = "--report") -> None:
    """``check_report`` for a script of scripts/, which no ``gdm_edge.cli.run`` wraps: a refusal is its one
    line, exit 2, before the work (a .toml or a binary file as the report was written over, or a
    UnicodeDecodeError at the end of it)."""
    try:
        check_report(path, flag)
    except GdmError as e:
        sys.stderr.write(f"{prog}: error: {e}\n")
        raise SystemExit(EXIT_USAGE) from None


@contextlib.contextmanager
def _locked(path: Path):
    """Hold an exclusive lock on ``path``'s sidecar ``.lock`` file where the OS has ``flock``, so
    generators run side by side (two results scripts, an experiment) never drop each other's section.

    The sidecar is removed on release, while still held, so none is left beside the report. A writer
    that was waiting for it then holds the lock of a file no longer there: it sees that the path names
    another file, or none (the inode of its descriptor against the path's), and locks afresh, so two
    writers never hold two different sidecars at once. A holder killed (-9) leaves it, for the next
    writer to use and remove."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; one writer at a time is then the user's care
        yield
        return
    lock = path.with_name(path.name + ".lock")
    while True:
        fh = open(lock, "a")
        try:
            fcntl.flock(fh, fcntl.LOCK_EX)
            held, there = os.fstat(fh.fileno()), os.stat(lock)
            if (held.st_dev, held.st_ino) == (there.st_dev, there.st_ino):
                break
        except FileNotFoundError:  # removed by the holder it waited for
            pass
        except BaseException:
            fh.close()
            raise
        fh.close()
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            lock.unlink()
        fh.close()  # releases the lock


def replace_section(path: str | Path, name: str, body: str, title: str | None = None) -> None:
    path = Path(path)
    begin, end = f"<!-- BEGIN {name} (generated; do not edit) -->", f"<!-- END {name} -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    with _locked(path):
        text = path.read_text(encoding="utf-8") if path.exists() else (f"# {title}\n\n" if title else "")
        if begin in text and end in text:
            pre, rest = text.split(begin, 1)
            _, post = rest.split(end, 1)
            text = pre + block + post
        else:
            text = text.rstrip() + "\n\n" + block + "\n"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)  # a reader never sees half a file
