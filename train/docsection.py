"""Replace a generated section of a Markdown file between BEGIN/END markers."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


@contextlib.contextmanager
def _locked(path: Path):
    """Hold an exclusive lock on ``path``'s sidecar ``.lock`` file where the OS has ``flock``, so
    generators run side by side (two results scripts, an experiment) never drop each other's section."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; one writer at a time is then the user's care
        yield
        return
    lock = path.with_name(path.name + ".lock")
    with open(lock, "a") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def replace_section(path: str | Path, name: str, body: str, title: str | None = None) -> None:
    path = Path(path)
    begin, end = f"<!-- BEGIN {name} (generated; do not edit) -->", f"<!-- END {name} -->"
    block = f"{begin}\n{body.rstrip()}\n{end}"
    with _locked(path):
        text = path.read_text() if path.exists() else (f"# {title}\n\n" if title else "")
        if begin in text and end in text:
            pre, rest = text.split(begin, 1)
            _, post = rest.split(end, 1)
            text = pre + block + post
        else:
            text = text.rstrip() + "\n\n" + block + "\n"
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)  # a reader never sees half a file
