"""Command-line plumbing shared by every gdm-edge command.

Contract (DESIGN.md): a human summary on stdout, or one JSON object with
``--json``; logs and progress on stderr; exit 0 on success, 2 on bad usage or
bad input (one line naming the bad value), 1 on a failure during the work.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import logging
import os
import signal
import stat
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, NoReturn

from gdm_edge.errors import BusyError, ConfigError, GdmError, InputFileError, ModelMismatchError

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2
USAGE_ERRORS = (ConfigError, InputFileError, ModelMismatchError, BusyError)


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage dump) and exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


class MissingExtra(GdmError):
    def __init__(self, extra: str, module: str):
        self.extra, self.module = extra, module
        super().__init__(f"this command needs {module}, which is in the [{extra}] extra: pip install 'gdm-edge[{extra}]'")

    def __reduce__(self):  # raised in a gdm-experiment worker: pickled back with its message
        return type(self), (self.extra, self.module)


def require_extra(extra: str, *modules: str) -> None:
    """Check that an optional dependency is installed; MissingExtra (exit 2) with the pip line if absent.

    It finds each module without importing it, so a command pays for torch or matplotlib only where
    it uses them: a finished experiment's re-render uses neither.
    """
    import importlib.util

    for m in modules:
        try:
            found = importlib.util.find_spec(m) is not None
        except (ImportError, ValueError):  # a parent package missing, or a module set to None
            found = False
        if not found:
            raise MissingExtra(extra, m)


#: torch CPU threads a command may ask for (torch.set_num_threads crashes on absurd counts).
MAX_THREADS = 1024
#: Seeds run 0..2**32 - 1: numpy's generators take no negative one, and torch's manual_seed (of seeds
#: derived from it, e.g. 2·seed + 2) nothing past 2**63.
MAX_SEED = 2 ** 32 - 1


def check_seed(flag: str, seed: int) -> None:
    """A seed every generator of the project accepts (ConfigError naming the flag if not)."""
    if not 0 <= seed <= MAX_SEED:
        raise ConfigError(flag, seed, f"an integer in 0..{MAX_SEED}")


def check_writable(path: str | os.PathLike) -> None:
    """Before any work: that a file can be written at ``path`` (its folder is created if missing), by
    creating and removing a probe beside it; InputFileError with the system's reason if not, so that
    an output that cannot be written is refused at the start, not after the work it would hold."""
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_file():  # a directory, /dev/null, a pipe: the atomic rename would replace it
        raise InputFileError(path, "not a regular file")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputFileError(path, f"cannot write there ({e.strerror or e})") from e


def check_suffix(flag: str, path: str | os.PathLike, suffixes: Iterable[str], what: str = "a path") -> None:
    """An output path whose name ends in one of ``suffixes`` (".csv"; case aside): ConfigError naming
    ``flag`` if not, before any work, so that a slip (an input's name given as the output) is not
    written over, and the file is what its name says."""
    suffixes = tuple(suffixes)
    if Path(path).suffix.lower() not in {s.lower() for s in suffixes}:
        raise ConfigError(flag, str(path), f"{what} ending in {', '.join(suffixes)}")


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether ``a`` and ``b`` name one existing file: through a symlink, a hard link, ``./`` or ``..``
    (``os.path.samefile``); False where either does not exist."""
    try:
        return os.path.samefile(a, b)
    except (OSError, ValueError):
        return False


def refuse_an_input_as_output(outputs: Iterable[tuple[str, Any]], inputs: Iterable[tuple[str, Any]]) -> None:
    """Before any work: no output of a command is one of its own inputs (``same_file``), which writing it
    would destroy (``gdm-fly --model m.onnx --log m.onnx`` made the model a flight log). ``outputs`` and
    ``inputs`` are (flag, path) pairs, a None path skipped. InputFileError (exit 2) naming both flags;
    nothing is touched."""
    inputs = [(flag, p) for flag, p in inputs if p is not None]
    for out_flag, out in outputs:
        if out is None:
            continue
        for in_flag, p in inputs:
            if same_file(out, p):
                also = "" if os.fspath(out) == os.fspath(p) else f" ({p})"
                raise InputFileError(out, f"is this command's {in_flag} input{also}, which {out_flag} would "
                                          f"replace; pass another {out_flag}")


def seems_to_be(path: str | os.PathLike) -> str:
    """What a file looks like by its first bytes, for a refusal that names it: "a gdm-export ONNX model",
    "a torch checkpoint", "a flight log", "a gdm-sim-truth/1 file" (JSON with a ``format`` among its first
    keys), "a CSV file with columns a,b,c", "a TOML file", "a text file beginning '...'", "binary data"."""
    import codecs
    import re

    try:
        with open(path, "rb") as fh:
            head = fh.read(4096)
            size = os.fstat(fh.fileno()).st_size
    except OSError as e:
        return f"a file that cannot be read ({e.strerror or e})"
    if not head:
        return "an empty file"
    if head.startswith(b"PK\x03\x04"):  # torch.save's zip: its first member is NAME/data.pkl
        return "a torch checkpoint" if b"data.pkl" in head[:256] else "a zip archive"
    for magic, what in ((b"\x89PNG\r\n\x1a\n", "a PNG image"), (b"%PDF", "a PDF document"),
                        (b"\x1f\x8b", "gzip data"), (b"\x7fELF", "a program"), (b"\x80", "a Python pickle")):
        if head.startswith(magic):
            return what
    if head[:1] == b"\x08" and size <= 1 << 28:  # ModelProto's field 1, ir_version
        from gdm_edge.meta import ONNX_META_KEY
        from gdm_edge.onnx_lite import read_onnx

        try:
            graph = read_onnx(path)
        except InputFileError:
            pass
        else:
            return "a gdm-export ONNX model" if ONNX_META_KEY in graph.metadata else "an ONNX model"
    try:  # a multi-byte character cut at 4096 bytes is no reason to call it binary
        text = codecs.getincrementaldecoder("utf-8")().decode(head, final=len(head) == size)
    except UnicodeDecodeError:
        return "binary data"
    if "\x00" in text:
        return "binary data"
    fmt = json_format(head)
    if fmt is not None:
        from gdm_edge.flightlog import FORMAT as FLIGHT_LOG

        return "a flight log" if fmt == FLIGHT_LOG else f"a {fmt} file"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    first = lines[0] if lines else ""
    suffix = Path(path).suffix.lower()
    if first.startswith(("{", "[")) and suffix in (".json", ".jsonl"):
        return "JSON data"
    if suffix == ".md":
        return "a Markdown file"
    if re.fullmatch(r"\[[\w.\-\" ]+\]|[\w.\-\"]+\s*=.*", next((ln for ln in lines if ln[0] != "#"), "")):
        return "a TOML file"
    if re.fullmatch(r"[^\s,]+(,[^\s,]+)+", first):
        return f"a CSV file with columns {first[:60]}" + ("..." if len(first) > 60 else "")
    return f"a text file beginning {first[:40]!r}"


def json_format(head: bytes) -> str | None:
    """The ``format`` of the JSON object ``head`` (a file's first bytes) begins with, where it is among
    its first keys, as gdm-edge's writers put it (``{"kind": "header", "format": "gdm-edge/flight-log/1"``,
    ``{"format": "gdm-sim-truth/1"``); None otherwise. A file cut short after it still has it."""
    import re

    m = re.match(rb'\s*\{[^{}\[\]]{0,200}?"format"\s*:\s*"([^"\\\n]{1,100})"', head)
    return m.group(1).decode("utf-8", "replace") if m else None


def file_head(path: str | os.PathLike, n: int = 4096) -> bytes:
    """The first ``n`` bytes of ``path`` (b"" where it cannot be read)."""
    try:
        with open(path, "rb") as fh:
            return fh.read(n)
    except OSError:
        return b""


def refuse_to_replace(path: str | os.PathLike, flag: str, overwrite: bool, kind: str,
                      is_kind: Callable[[Path], bool], holds: Callable[[Path], str] | None = None,
                      hint: str = "") -> None:
    """``path``, a command's output, exists and is not empty: InputFileError (exit 2; the file left as it
    is) unless it is recognisably ``kind``, the command's own (``is_kind``), and ``overwrite``. A file of
    another kind is refused with --overwrite too, saying what it ``seems_to_be``: --overwrite replaces the
    command's own earlier output, never a model or a config given as the output by mistake (as gdm-demo
    --overwrite replaces only a train/ that is a gdm-train folder). One of ``kind`` without --overwrite is
    refused saying what it holds (``holds``, else ``kind``) and how to keep or replace it."""
    path = Path(path)
    if not is_kind(path):
        raise InputFileError(path, f"exists and is not {kind} (it seems to be {seems_to_be(path)}): --overwrite "
                                   f"replaces only {kind}; pass another {flag}")
    if not overwrite:
        raise InputFileError(path, f"exists ({holds(path) if holds else kind}); pass another {flag}{hint}, "
                                   "or --overwrite")


def try_flock(f) -> bool | None:
    """Take an exclusive ``flock`` on the open file ``f`` without waiting: True (held until ``f`` is closed,
    or its process ends however it ends), False if another open file holds it, None where nothing can be
    locked: an OS with no ``flock`` (Windows), or a filesystem that refuses it (ENOLCK, EOPNOTSUPP; NFS,
    where Linux makes it a POSIX lock, which needs a file open for writing: EBADF), which was a traceback."""
    try:
        import fcntl
    except ImportError:
        return None
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:
        return None
    return True


def flock_holder(f) -> int | None:
    """The pid that holds a ``flock`` on the open file ``f``, where the OS says (Linux's /proc/locks); else None."""
    try:
        st = os.fstat(f.fileno())
        key = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
        with open("/proc/locks", encoding="ascii", errors="replace") as fh:
            for line in fh:  # "1: FLOCK  ADVISORY  WRITE 13070 fe:00:2146324 0 EOF" (a waiter's has "->" second)
                parts = line.split()
                if len(parts) >= 6 and parts[1] == "FLOCK" and parts[5] == key:
                    return int(parts[4])
    except (OSError, ValueError, AttributeError):  # no /proc (macOS), no os.major (Windows)
        pass
    return None


def is_open_at(f, path: str | os.PathLike) -> bool:
    """Whether the open file ``f`` is still the file at ``path`` (not one removed or renamed since it was opened)."""
    try:
        st, here = os.fstat(f.fileno()), os.stat(path)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == (here.st_dev, here.st_ino)


def remove_output(path: str | os.PathLike, whose: str, folder: bool = False) -> None:
    """Remove ``path``, an earlier run's output (an --overwrite's, before the run writes its own), where
    there is one: a file or a link (never what it points to), or with ``folder`` a folder and all in it.
    InputFileError (exit 2) naming it, "cannot remove ``whose``", where it cannot be removed."""
    import shutil

    path = Path(path)
    try:
        if folder and path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    except OSError as e:
        raise InputFileError(path, f"cannot remove {whose} ({e.strerror or e})") from e


def make_out_dir(path: str | os.PathLike) -> None:
    """Create the output directory ``path`` (and its parents) before any work; InputFileError with
    the system's reason if it cannot be one (a file of that name, a parent that is a file, no
    permission, a full disk)."""
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputFileError(path, f"not usable as an output directory ({e.strerror or e})") from e


def emit(result: dict[str, Any], as_json: bool, human: Callable[[dict[str, Any]], str]) -> None:
    if as_json:
        sys.stdout.write(json.dumps(result, sort_keys=False) + "\n")
    else:
        sys.stdout.write(human(result).rstrip("\n") + "\n")
    sys.stdout.flush()


LOG_EVERY_S = 60.0
"""Off a terminal, a progress bar's line at most this often: a log of a training hours long says how far it got."""


def progress_bar(**kw: Any):
    """A tqdm bar on stderr: live on a terminal; on a captured one (``2>log``, a pipe) a line at the start,
    at most one every ``LOG_EVERY_S`` and the final one, once, at close, each ended by a newline. tqdm
    redraws with a carriage return, which a log keeps: each redraw was a line there, the final one twice
    (the last update's, then close's, with a set_postfix between them)."""
    from tqdm import tqdm

    file = kw.pop("file", None) or sys.stderr
    isatty = getattr(file, "isatty", None)
    if isatty is not None and isatty():
        return tqdm(file=file, **kw)

    class Lines(tqdm):
        said: str | None = None
        said_t = 0.0

        def refresh(self, nolock: bool = False, lock_args: Any = None) -> bool:
            # update() redraws every mininterval, set_postfix() at every call: a log gets a line a minute
            if self.said is not None and time.monotonic() - self.said_t < LOG_EVERY_S:
                return False
            if self.total is not None and self.n >= self.total:  # the final line is close's, drawn once
                return False
            return super().refresh(nolock, lock_args)

        def display(self, msg: str | None = None, pos: int | None = None) -> bool:
            if msg == "":  # a clear, at close: a log keeps what it was told
                return False
            line = str(self) if msg is None else msg
            if line != self.said:
                self.fp.write(line + "\n")
                self.fp.flush()
                self.said, self.said_t = line, time.monotonic()
            return True

        def close(self) -> None:
            if not self.disable:  # the final line (tqdm's own leave would draw it, then a second newline)
                self._ema_dt = lambda: None  # the overall rate, as tqdm's close shows it
                self.display()
            self.leave = False
            super().close()

    return Lines(file=file, **{**kw, "dynamic_ncols": False})


STOP_SIGNALS: tuple[int, ...] = tuple(s for s in (signal.SIGTERM, getattr(signal, "SIGHUP", None)) if s is not None)
"""The signals every long-running command takes as a Ctrl-C: SIGTERM (``kill``, a service manager, a
scheduler's pre-emption) and SIGHUP (its terminal or ssh session gone; not on Windows)."""


def not_ignored(signums) -> tuple[int, ...]:
    """Those of ``signums`` this process does not ignore: under ``nohup`` SIGHUP stays ignored."""
    return tuple(s for s in signums if signal.getsignal(s) is not signal.SIG_IGN)


@contextlib.contextmanager
def signals_interrupt(*signums: int) -> Iterator[None]:
    """Within the block, each of ``signums`` raises ``KeyboardInterrupt(name)`` in the main
    thread, as Ctrl-C does: the same clean ending for a service manager's SIGTERM (systemd,
    docker stop, SLURM) and for the SIGHUP of a dropped ssh session.  A signal already set to
    be ignored (``nohup``) stays ignored; off the main thread nothing is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_interrupt(signum, frame) -> None:
        _stops.append(signal.Signals(signum).name)
        raise KeyboardInterrupt(signal.Signals(signum).name)

    _stops.clear()
    previous = {s: signal.signal(s, raise_interrupt) for s in not_ignored(signums)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        _stops.clear()


_stops: list[str] = []  # the signals signals_interrupt's handler took in its block (empty outside one)


def raise_if_stopped() -> None:
    """KeyboardInterrupt again, naming the signal, if signals_interrupt's handler took one in this block.
    The handler's own can be lost: a C extension that checks for signals in a long call runs the Python
    handler and may clear the exception it raised (a SIGTERMed gdm-export finished its export and exited 0,
    one run in four beside another busy process). Called at the main flow's step boundaries (each move
    of a mission, each stage of an export), where a stop must not be lost; never once a KeyboardInterrupt
    has been caught (a landing under way), since it would be raised there again."""
    if _stops:
        raise KeyboardInterrupt(_stops[0])


class StopSignals:
    """A Ctrl-C, SIGTERM and SIGHUP, counted in ``got`` as they come, not raised: for a command that looks
    at them between its own steps (where a KeyboardInterrupt raised anywhere could land in the middle of
    one) and passes them on to the processes it runs."""

    def __init__(self) -> None:
        self.got: list[int] = []

    def __call__(self, signum, frame) -> None:
        self.got.append(signum)

    @contextlib.contextmanager
    def installed(self) -> Iterator["StopSignals"]:
        """Within the block (main thread only; an ignored signal stays ignored: nohup, ``cmd &``)."""
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        previous = {s: signal.signal(s, self) for s in not_ignored((signal.SIGINT, *STOP_SIGNALS))}
        try:
            yield self
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


def keep_inherited_fds() -> None:
    """In a command another started, before its work: the descriptors it was given besides stdin, stdout and
    stderr (a gdm-demo step's: its --out's run.lock, whose lock it shares) made not inheritable, as Python
    makes its own, so that no program it runs (``os.system``'s shell, a tool a library starts) holds them on
    after it. A fork of it (a pool's worker) has them still, as it has every descriptor. Where there is no
    /dev/fd to list them (Windows), nothing is done."""
    try:
        fds = [int(n) for n in os.listdir("/dev/fd")]
    except (OSError, ValueError):
        return
    for fd in fds:
        if fd > 2:
            with contextlib.suppress(OSError):  # the listing's own, closed since
                os.set_inheritable(fd, False)


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def stop_with_parent(parent: int) -> None:
    """In a command another started (gdm-demo's steps), first thing: one SIGTERM to this process when
    ``parent`` ends, however it ends. A SIGKILL runs none of gdm-demo's handlers, and each step runs in a
    session of its own (out of the terminal's reach): gdm-sim listened and gdm-fly flew on forever. The
    SIGTERM is each command's own clean stop (gdm-fly lands what it flew, gdm-sim writes its truth).

    On Linux, prctl(PR_SET_PDEATHSIG), set in the child itself: a ``preexec_fn`` is not safe in a parent
    with threads, as gdm-demo is (its sim's stderr relay). The kernel signals the child when the *thread*
    that started it ends (gdm-demo starts its steps from the thread that runs it to their end), and
    again each time the child is handed on to another of the parent's threads as they end in turn: so
    it sends SIGUSR1, and the first of those sends the SIGTERM, the others ignored (a second SIGTERM is
    gdm-fly's "stop waiting for the landing"). A ``parent`` gone before the prctl (this process then has
    another parent, init or a subreaper) sends nothing: this process ends at once, as the SIGTERM would
    have ended it. Elsewhere on POSIX (or without prctl), a thread looks for a new parent every 0.5 s,
    as gdm-experiment's workers watch their driver. On Windows nothing is done."""
    if sys.platform == "win32":
        return
    if not _parent_death_signal():
        threading.Thread(target=_watch_parent, args=(parent,), name="gdm-parent-watch", daemon=True).start()
    elif os.getppid() != parent:
        os._exit(128 + signal.SIGTERM)


def _parent_death_signal() -> bool:
    """Linux's PR_SET_PDEATHSIG set to SIGUSR1, whose first coming sends this process a SIGTERM; False
    where it cannot be set (another OS, a libc without prctl)."""
    if not sys.platform.startswith("linux"):
        return False
    import ctypes

    def parent_gone(signum, frame) -> None:
        signal.signal(signum, signal.SIG_IGN)
        _parent_gone()

    previous = signal.signal(signal.SIGUSR1, parent_gone)
    try:
        if ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGUSR1, 0, 0, 0) == 0:
            return True
    except (OSError, AttributeError):
        pass
    signal.signal(signal.SIGUSR1, previous)
    return False


def wait_for_a_new_parent(parent: int, poll_s: float = 0.5) -> None:
    """Return once this process's parent is no longer ``parent`` (it ended: init or a subreaper took this
    process on), looking every ``poll_s``: a watchdog thread's, where no death signal can be had."""
    while os.getppid() == parent:
        time.sleep(poll_s)


def _watch_parent(parent: int) -> None:
    wait_for_a_new_parent(parent)
    _parent_gone()


_gone = itertools.count()  # next() is one C call: no signal handler runs inside it


def _parent_gone() -> None:
    """The one SIGTERM, however many parent-death signals come (a second SIGUSR1 can trip the handler
    before its SIG_IGN is set). The parent read this process's piped stdout (a step's --json) and stderr
    (gdm-sim's, relayed): with it gone, the last write would end in a BrokenPipeError traceback on the
    user's terminal. Those pipes now lead to /dev/null; a stderr that is the terminal stays."""
    if next(_gone):
        return
    null = os.open(os.devnull, os.O_WRONLY)
    for fd in (1, 2):
        with contextlib.suppress(OSError):
            if stat.S_ISFIFO(os.fstat(fd).st_mode) or stat.S_ISSOCK(os.fstat(fd).st_mode):
                os.dup2(null, fd)
    os.close(null)
    os.kill(os.getpid(), signal.SIGTERM)


#: The loggers whose INFO a command shows: the packages' module loggers and the commands' own.
PROJECT_LOGGERS = ("gdm_edge", "train", "export", "firmware_sim", "gdm-fly", "gdm-export", "gdm-experiment")


def run(main: Callable[[list[str] | None], int], argv: list[str] | None = None, prog: str = "gdm") -> int:
    """Run a command body, mapping domain errors to one line and exit codes."""
    # progress at INFO from this project's loggers only: a library's INFO (torch's "FakeTensor cache
    # stats" at exit, after "interrupted") is no message of ours; its warnings still show
    logging.basicConfig(level=logging.WARNING, format=f"{prog}: %(message)s", stream=sys.stderr)
    for name in PROJECT_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO)
    try:
        return int(main(argv) or 0)
    except (MissingExtra, *USAGE_ERRORS) as e:
        sys.stderr.write(f"{prog}: error: {e}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write(f"{prog}: interrupted\n")
        return 130
    except GdmError as e:
        sys.stderr.write(f"{prog}: failed: {e}\n")
        return EXIT_FAILURE


def entry(main: Callable[[list[str] | None], int], prog: str) -> Callable[[], None]:
    """Wrap ``main`` as a console-script entry point."""

    def _entry() -> None:
        sys.exit(run(main, None, prog))

    return _entry
