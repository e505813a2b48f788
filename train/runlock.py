"""One writer per output directory.

``gdm-train --out DIR``, ``gdm-experiment --out DIR`` and ``gdm-demo --out DIR`` hold an exclusive advisory lock
(``flock``) on ``DIR/run.lock`` while they run, with who holds it written inside (pid, command,
workers, start). A second command on the same directory (a second terminal, the same command
re-run while the first is still going) would train the same tasks into the same checkpoint and
metrics files: it stops at once instead, naming the first (exit 2). The kernel drops the lock
when the last process holding it ends, however it ends (Ctrl-C, ``kill -9``, a crash), so a lock is
never left stale; the file itself stays (removing it would let two processes lock two different files).
A child given the lock's descriptor holds it too (gdm-demo's steps: ``hold`` yields it): after a ``kill -9``
of gdm-demo its steps, still finishing, keep the directory theirs, and the refusal says so.

``holder(DIR)`` says who holds it without taking it (``gdm-experiment --status``).
Where the OS has no ``flock`` (Windows) nothing is locked, as in ``train.docsection``.
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Iterator

from gdm_edge.cli import make_out_dir
from gdm_edge.errors import BusyError, InputFileError

LOCK = "run.lock"


@contextlib.contextmanager
def hold(out: Path, command: str, **info) -> Iterator[int | None]:
    """Hold ``out/run.lock`` for the block (creating ``out``), or raise BusyError naming the holder.
    A directory this call created is removed again if the block fails leaving nothing else in it.
    Yields the lock's descriptor (None where nothing is locked): not inheritable, but a child started
    with it in ``pass_fds`` shares the lock, which then lasts until this process and each such child
    have ended."""
    try:
        import fcntl
    except ImportError:  # nothing to lock with (Windows), but the directory is made and checked all the same
        make_out_dir(out)
        yield None
        return
    created = not out.exists()
    make_out_dir(out)
    try:
        fh = open(out / LOCK, "a+", encoding="utf-8")
    except OSError as e:  # no write permission in it, a full disk
        raise InputFileError(out, f"not usable as an output directory ({e.strerror or e})") from e
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        who = _read(fh)
        fh.close()
        raise busy(out, who) from None
    ok = False
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(json.dumps({"pid": os.getpid(), "command": command, "start_unix_s": round(time.time(), 1), **info}))
        fh.flush()
        yield fh.fileno()
        ok = True
    finally:
        left_empty = created and not ok and [p.name for p in out.iterdir()] == [LOCK]
        if left_empty:  # unlinked while still held: whoever opened it meanwhile is refused, not let in
            (out / LOCK).unlink()
        else:
            fh.seek(0)
            fh.truncate()
        fh.close()  # closing the last descriptor releases the lock
        if left_empty:
            with contextlib.suppress(OSError):  # another command has written there since
                out.rmdir()


def holder(out: Path) -> dict | None:
    """Who holds ``out/run.lock`` now (the record ``hold`` wrote; ``{}`` if unreadable), or None."""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        fh = open(out / LOCK, encoding="utf-8")
    except FileNotFoundError:
        return None
    with fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read(fh)
        fcntl.flock(fh, fcntl.LOCK_UN)
        return None


def busy(out: Path, who: dict) -> BusyError:
    """The refusal of ``out``, held by ``who`` (a holder record): wait for it, or kill its pid; one whose
    pid has ended (a ``kill -9``ed gdm-demo) holds it through the processes it started, still finishing:
    wait for them (its pid is no process to kill)."""
    if _ended(who.get("pid")):
        return BusyError(out, describe(who), hint="wait for them to finish")
    return BusyError(out, describe(who), who.get("pid"))


def describe(who: dict) -> str:
    """``gdm-experiment (pid 15129, 3 workers, local engine) since 2026-12-17 06:58 UTC``, from a holder record;
    ``gdm-demo (pid 15129, ended; the processes it started still finishing) since ...`` once its pid has ended,
    the lock still held."""
    if not who:
        return "another process"
    gone = ["ended; the processes it started still finishing"] if _ended(who.get("pid")) else []
    extra = ", ".join([f"pid {who.get('pid', '?')}"] + [f"{v} {k}" for k, v in who.items()
                                                      if k not in ("pid", "command", "start_unix_s")] + gone)
    since = who.get("start_unix_s")
    when = f" since {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime(since))}" if since else ""
    return f"{who.get('command', 'another process')} ({extra}){when}"


def _ended(pid) -> bool:
    """Whether the process ``pid`` (a record's) has ended: none there, or a zombie (Linux's /proc)."""
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # another user's: there
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[:1] in (["Z"], ["X"])
    except (OSError, IndexError):
        return False


def _read(fh) -> dict:
    try:
        fh.seek(0)
        rec = json.loads(fh.read() or "{}")
        return rec if isinstance(rec, dict) else {}
    except (OSError, ValueError):
        return {}
