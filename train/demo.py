"""``gdm-demo``: the whole product in one command — train → export → simulate → fly → map.

1. a policy: the small model the package ships (``train/models/fast_all.pt``, one policy for
   a gas of unknown type, made by the repo's own ``gdm-train --config fast --gas all --seed 0 --threads 1``;
   train/models/README.md), or ``--train`` to train one now with ``train/configs/fast.toml``,
   or ``--model PATH.pt``,
2. ``gdm-export`` to ONNX with its parity proof,
3. ``gdm-sim`` (ArduPilot- or PX4-like) on a loopback UDP port, with a truth file,
4. ``gdm-fly`` the ONNX policy against it (torch-free process),
5. ``gdm-map`` the flight against the simulator's truth.

Each step is the real command in a child process; their outputs land in ``--out``: an ``--out``
holding a demo is refused unless ``--overwrite``, which removes that demo's outputs first, and one
another gdm-demo is running in (its ``run.lock``, held from start to end, train.runlock) is refused
either way, naming it. Exit 0:
the mission completed and is mapped; 1: gdm-fly aborted it (a flight with samples is still
mapped) or a step failed; otherwise a step's own exit code (2: it refused its input). Nothing is
mapped unless gdm-fly reports a flight. gdm-sim's port is one gdm-demo picks free: one another process
takes before gdm-sim binds it is picked again (``PORT_TRIES`` in all). A gdm-sim that ends before gdm-demo
stops it (at start, or during the flight: gdm-fly is then stopped) is named in one line, with its exit
code (gdm-demo's, 1 where it was 0) and its stderr's last lines, and nothing is mapped.

A Ctrl-C, a SIGTERM (``kill``) or a SIGHUP (the terminal gone) stops the demo, the same whichever way
it came. Each step runs in a session of its own, so the terminal's Ctrl-C, sent to its whole foreground
group, reaches gdm-demo alone, as a ``kill`` of gdm-demo's pid does; gdm-demo passes each such signal on
to the step running, once: gdm-fly lands the vehicle on the first (a second is gdm-fly's own second
Ctrl-C: it stops waiting for the landing), gdm-train finishes the episodes in flight and checkpoints,
gdm-export and gdm-map end. gdm-sim gets none: it is stopped (SIGTERM, its truth written) once gdm-fly
has ended, so the landing has its vehicle. No step starts after a stop, but a flight gdm-fly reports
with a sample is still mapped, as after its exit 1; then gdm-demo exits 130, its line
``gdm-demo: interrupted``. Every way gdm-demo ends but a SIGKILL stops the step and sim it started; on
Linux a SIGKILL does too: each gets one SIGTERM as gdm-demo dies (PR_SET_PDEATHSIG; elsewhere on POSIX
within 0.5 s), gdm-fly ending its mission as the sim stops (its landing has no vehicle left). The steps
share the --out's run.lock, so it is held until the last of them has ended, and a second gdm-demo meanwhile
is refused, told they are finishing.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Sequence

from gdm_edge.cli import (EXIT_FAILURE, EXIT_OK, EXIT_USAGE, ArgumentParser, StopSignals, check_seed, emit, entry,
                          refuse_an_input_as_output, remove_output, require_extra)
from gdm_edge.errors import ConfigError, GdmError, InputFileError, ModelMismatchError
from gdm_edge.plume import parse_gas

SHIPPED = Path(__file__).resolve().parent / "models" / "fast_all.pt"
"""The demo's default policy: trained on every gas type (each episode drew one), so it flies any
``--gas``; on each type it maps as well as that type's own fast policy (docs/training.md)."""


GRID = 16
"""The grid side gdm-demo simulates and flies (gdm-sim's and gdm-fly's default): a model for another is refused."""


class StepFailed(GdmError):
    """A step's command ended with an exit code other than success: gdm-demo ends with that code."""

    def __init__(self, step: str, code: int, why: str = ""):
        self.step, self.code = step, code
        said = "refused its input (exit 2; its own line above says why)" if code == EXIT_USAGE else f"exited {code}"
        super().__init__(f"{step}: gdm-{step} {said}{why}")


class SimFailed(StepFailed):
    """gdm-sim ended before gdm-demo stopped it: no vehicle to fly, or none left; gdm-demo ends with its
    exit code (1 where it ended with 0), naming it, with the last lines it wrote on its stderr."""

    def __init__(self, returncode: int, when: str, tail: list[str]):
        code = _exit_code(returncode)
        how = (f"was killed by {_signal_name(-returncode)} (exit {code})" if returncode < 0 else
               f"exited {code}" if code else "ended on its own (exit 0)")
        said = " | ".join(tail)
        said = said if len(said) <= 500 else "..." + said[-497:]
        self.step, self.code = "sim", code or EXIT_FAILURE
        GdmError.__init__(self, f"sim: gdm-sim {how} {when}: no flight to map; its stderr ended: {said or '(nothing)'}")


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class Sim:
    """The gdm-sim process, its stderr passed on to gdm-demo's as it comes and its last lines kept, so that
    a sim that ends on its own is named with what it said."""

    TAIL = 3

    def __init__(self, cmd: list[str], pass_fds: Sequence[int] = ()):
        # a session of its own: a terminal's Ctrl-C (or SIGHUP) does not reach it, so it is still there for
        # gdm-fly's landing; gdm-demo stops it (``stop``) once gdm-fly has ended. ``pass_fds``: Stops.pass_fds
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     errors="replace", start_new_session=True, pass_fds=pass_fds)
        self._tail: collections.deque[str] = collections.deque(maxlen=self.TAIL)
        self._spoke = threading.Event()  # its first line written (once up, "... vehicle on URL"), or its stderr closed
        self._relay = threading.Thread(target=self._pass_on, name="gdm-sim stderr", daemon=True)
        try:
            self._relay.start()
        except BaseException:  # no thread to be had: nothing else would stop it
            self.proc.kill()
            self.proc.wait()
            raise

    def _pass_on(self) -> None:
        for line in self.proc.stderr:
            sys.stderr.write(line)
            sys.stderr.flush()
            if line.strip():
                self._tail.append(line.strip())
                self._spoke.set()
        self._spoke.set()
        self.proc.stderr.close()

    def started(self, within: float = 30.0, stops: Stops | None = None) -> bool:
        """Whether the sim is up: once its first line (its links open, or its error) or ``within`` s, it
        has not ended 1 s later (a refused start exits at once after its line). A stop signal in ``stops``
        ends the wait at once (then the caller stops)."""
        deadline = time.monotonic() + within
        while not self._spoke.wait(timeout=POLL_S) and time.monotonic() < deadline:
            if stops is not None and stops.got:
                return self.proc.poll() is None
        try:
            self.proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            return True
        return False

    def failed(self, when: str) -> SimFailed:
        """The sim, ended: its exit code and the tail of its stderr (read to its end) as an error."""
        self.proc.wait()
        self._relay.join(timeout=10)
        return SimFailed(self.proc.returncode, when, list(self._tail))

    def refused_a_held(self, url: str) -> bool:
        """Whether the sim, ended, refused ``url`` as a port another process holds (exit 2, its line last)."""
        from gdm_edge.mavlink_link import port_held

        return self.proc.returncode == EXIT_USAGE and list(self._tail)[-1:] == [f"gdm-sim: error: {port_held(url)}"]

    def stop(self) -> None:
        """SIGTERM, not SIGINT: a `gdm-demo &` in a script starts with SIGINT ignored, and the sim inherits
        that, so a SIGINT left it running without writing the truth (gdm-sim stops on either); SIGKILL if it
        is still there after 30 s. Then its last lines are passed on before gdm-demo's next."""
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        self._relay.join(timeout=10)


def _exit_code(returncode: int) -> int:
    """A child's exit code as this process's: a child killed by signal N (returncode -N) is 128 + N, as in a shell."""
    return 128 - returncode if returncode < 0 else returncode


def _cmd(module: str, *args: str) -> list[str]:
    """A step's command: ``module``'s cli, stopped (one SIGTERM, each command's clean stop) should gdm-demo
    end without stopping it, as a SIGKILL ends it (gdm_edge.cli.stop_with_parent; Linux only). Started
    from the thread that runs gdm-demo to the end of its steps: the kernel's signal comes when the thread
    that started a process ends, not its process. The run.lock it is given (Stops.pass_fds) it keeps to
    itself (gdm_edge.cli.keep_inherited_fds)."""
    return [sys.executable, "-c", "from gdm_edge.cli import keep_inherited_fds, stop_with_parent; "
                                  f"stop_with_parent({os.getpid()}); keep_inherited_fds(); "
                                  f"from {module} import cli; cli()", *args]


class StepTimedOut(GdmError):
    """A step's command did not end within its time: it was stopped, and gdm-demo fails."""

    def __init__(self, step: str, timeout: float):
        super().__init__(f"{step}: gdm-{step} did not end within {timeout:g} s, and was stopped")


POLL_S = 0.2
"""How often gdm-demo, waiting on a step, looks at the stop signals it has had (and passes them on)."""


class Stops(StopSignals):
    """gdm-demo's stop signals (Ctrl-C, SIGTERM, SIGHUP), counted in ``got`` as they come, never raised: the
    code that waits on a step passes them on (``pass_on``), each once, to the step running then, and starts
    no step after one (``start``, ``check``).

    Each step runs in a session of its own, so the terminal's signals (a Ctrl-C goes to the whole foreground
    group, a closed terminal's SIGHUP too) reach gdm-demo alone, as a ``kill``'s does: a step gets one stop
    for each gdm-demo got, whichever way it came. gdm-fly lands on the first; a second is its own second
    Ctrl-C (it stops waiting for the landing). gdm-sim gets none: gdm-demo stops it once gdm-fly has ended.

    ``pass_fds``, the descriptors each step (and the sim) is given: the --out's run.lock, so that its lock
    lasts until the last step has ended, though gdm-demo was killed -9 (a second gdm-demo is refused while
    gdm-fly lands and gdm-sim writes its truth); no other process gets it."""

    def __init__(self, pass_fds: Sequence[int] = ()) -> None:
        super().__init__()
        self.pass_fds = tuple(pass_fds)
        self.step: subprocess.Popen | None = None
        self.passed = 0  # how many were passed on to ``step``
        self._next = 0  # got[_next:] not looked at yet

    def check(self) -> None:
        """KeyboardInterrupt once a stop signal has come: the next step is not started."""
        if self.got:
            raise KeyboardInterrupt(signal.Signals(self.got[0]).name)

    def start(self, cmd: list[str], after_a_stop: bool = False, **popen) -> subprocess.Popen:
        """``cmd`` started in a session of its own, as the step the signals from now on are passed on to;
        after a stop signal, none is (``check``) but with ``after_a_stop`` (the map of a flight it ended)."""
        seen = len(self.got)  # one that comes from now on is this step's: none is lost before it is known
        if not after_a_stop:
            self.check()
        proc = subprocess.Popen(cmd, start_new_session=True, pass_fds=self.pass_fds, **popen)
        self.step, self.passed, self._next = proc, 0, seen
        return proc

    def pass_on(self) -> None:
        """Each stop signal come since the last look, to the step, while it runs."""
        while self._next < len(self.got):
            signum = self.got[self._next]
            self._next += 1
            if self.step is not None and self.step.poll() is None:
                with contextlib.suppress(OSError):
                    self.step.send_signal(signum)
                self.passed += 1


def _wait(proc: subprocess.Popen, timeout: float, stops: Stops | None = None, check=None) -> str:
    """``proc``'s stdout once it has ended; TimeoutExpired after ``timeout`` s. Meanwhile, every ``POLL_S``,
    the stop signals come are passed on to it, and ``check()`` is called (it may stop ``proc`` and raise)."""
    deadline = time.monotonic() + timeout
    while True:
        if stops is not None:
            stops.pass_on()
        try:  # communicate again after its TimeoutExpired keeps what it read so far
            return proc.communicate(timeout=max(0.0, min(deadline - time.monotonic(), POLL_S)))[0]
        except subprocess.TimeoutExpired:
            if time.monotonic() >= deadline:
                raise
            if check is not None:
                check()


def _stop(proc: subprocess.Popen, stops: Stops | None = None) -> None:
    """SIGTERM (each gdm command stops cleanly on it: gdm-fly lands what it flew), unless a stop signal was
    passed on to it already (a second would be gdm-fly's "stop waiting for the landing"), then SIGKILL if it
    is still there after 120 s. A stop signal that comes meanwhile is passed on."""
    if stops is None or stops.step is not proc or not stops.passed:
        proc.send_signal(signal.SIGTERM)
    try:
        _wait(proc, 120, stops)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def _finish(step: str, proc: subprocess.Popen, timeout: float, sim: Sim | None = None,
            stops: Stops | None = None) -> subprocess.CompletedProcess:
    """Wait for a step's process, passing ``stops`` on to it; past ``timeout`` it is stopped (``_stop``).
    With ``sim``, the vehicle it flies: a sim that ends first stops it too (it has no vehicle left), and
    SimFailed says so. An error of gdm-demo's own stops it too: in its session, nothing else would."""

    def sim_gone() -> None:
        if sim is not None and sim.proc.poll() is not None:
            _stop(proc, stops)
            raise sim.failed(f"while gdm-{step} ran (gdm-{step} was stopped)") from None

    try:
        out = _wait(proc, timeout, stops, sim_gone)
    except subprocess.TimeoutExpired:
        _stop(proc, stops)
        raise StepTimedOut(step, timeout) from None
    finally:
        if proc.poll() is None:
            _stop(proc, stops)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out)


def _run(step: str, cmd: list[str], timeout: float, stops: Stops | None = None, after_a_stop: bool = False) -> dict:
    stops = stops or Stops()
    proc = stops.start(cmd, after_a_stop, stdout=subprocess.PIPE, text=True)
    sys.stderr.write(f"gdm-demo: {step}: {' '.join(cmd[3:])}\n")
    p = _finish(step, proc, timeout, stops=stops)
    if p.returncode != 0:
        raise StepFailed(step, _exit_code(p.returncode))
    return _last_json(p.stdout)


def _last_json(stdout: str) -> dict | None:
    """The JSON object a step's --json prints last on its stdout; None where it printed none."""
    lines = stdout.strip().splitlines()
    return json.loads(lines[-1]) if lines else None


def check_model(path: Path) -> None:
    """Before anything is made: ``path`` is a gdm-edge checkpoint for the demo's grid (train.checkpoint's
    load_model: it exists, is a torch checkpoint with metadata, weights and a network that match);
    InputFileError (exit 2) naming it if not. A bad one was refused by gdm-export, after the --out was made."""
    from train.checkpoint import load_model

    try:
        load_model(path, grid_size=GRID)
    except ModelMismatchError as e:
        raise InputFileError(path, f"{e.reason} (gdm-demo flies a {GRID} x {GRID} grid)") from e  # path said once


OUTPUTS = ("model.onnx", "truth.json", "flight.jsonl", "map.png", "train")
"""What a demo writes in its --out (train/, gdm-train's folder, with --train only)."""


def _outputs(train: bool) -> tuple[str, ...]:
    """The outputs this run writes: a run without --train leaves a train/ alone (its --model may be in it)."""
    return OUTPUTS if train else tuple(n for n in OUTPUTS if n != "train")


def _a_training(path: Path) -> bool:
    """``path`` is a gdm-train --out folder (its config.toml and a checkpoint or model), not just any train/."""
    return (path.is_dir() and not path.is_symlink() and (path / "config.toml").is_file()
            and any((path / n).is_file() for n in ("checkpoint.pt", "model.pt")))


def refuse_in_use(path: Path) -> None:
    """A gdm-train (or a gdm-demo --train) running on ``path``, or a gdm-demo on its --out (or its steps,
    finishing after a kill -9 of it), holds its ``run.lock`` (train.runlock): BusyError (exit 2) naming it.
    The lock ends with the last of them, so a run.lock a dead process left does not refuse."""
    from train.runlock import busy, holder

    who = holder(path)
    if who is not None:
        raise busy(path, who)


def refuse_a_demo_in(out: Path, train: bool, overwrite: bool, argv: Sequence[str] = ()) -> None:
    """A demo already in ``out`` would be replaced: InputFileError (exit 2) naming what it holds and the
    command that replaces it (``argv``, this run's flags, with --overwrite), unless ``overwrite``; a train/
    that is no gdm-train folder (a package's source, a dataset) is refused even then, and, with ``train``,
    one a training is running on (BusyError) whatever it holds. An ``out`` another gdm-demo is running in
    (its run.lock held) is refused first (BusyError): its demo is no previous one to replace."""
    if out.is_dir():  # a file is left to the --out's own refusal
        refuse_in_use(out)
    if train and (out / "train").is_dir():
        refuse_in_use(out / "train")
    held = [n for n in _outputs(train) if (out / n).exists() or (out / n).is_symlink()]
    if "train" in held and not _a_training(out / "train"):
        raise InputFileError(out / "train", "is no gdm-train folder (no config.toml and checkpoint): gdm-demo "
                                            "--train will not replace it; pass another --out")
    if held and not overwrite:
        rerun = shlex.join(["gdm-demo", *argv, "--overwrite"])
        raise InputFileError(out, f"holds a demo's {', '.join(held)}; to replace them, run `{rerun}`, "
                                  "or pass another --out")


def clear_a_demo_in(out: Path, train: bool) -> None:
    """Remove the outputs of the demo in ``out`` (there with --overwrite) before the first step, so that a
    step that fails leaves none of them to be taken for this run's: the previous flight, kept by a gdm-fly
    that flew nothing, was mapped against this run's truth. The steps then create their outputs afresh.
    The train/ goes first, removed holding its run.lock: a gdm-train started on it since the check is
    refused, or refuses this (BusyError), and then nothing is removed."""
    from train.runlock import hold

    for name in sorted(_outputs(train), key=lambda n: n != "train"):
        path = out / name
        if name == "train" and _a_training(path):
            with hold(path, "gdm-demo --overwrite"):
                remove_output(path, "the previous demo's", folder=True)
        else:
            remove_output(path, "the previous demo's")


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PORT_TRIES = 3
"""How many free ports gdm-demo gives gdm-sim in turn. One another process takes between gdm-demo's pick
and gdm-sim's bind is refused by gdm-sim (exit 2, "... is in use by another process"): gdm-demo chose it,
so it picks another, rather than end in the sim's refusal as the user's to act on."""


def _start_sim(cmd, stops: Stops) -> tuple[Sim, int]:
    """gdm-sim up, ``cmd(url)`` on a free loopback UDP port, and that port. One it finds taken as it binds
    it (its own refusal, word for word) is tried again on another, PORT_TRIES ports in all, and then
    SimFailed names them; any other end (its input refused) is SimFailed at once. No try after a stop."""
    tried: list[int] = []
    while True:
        stops.check()
        tried.append(_free_udp_port())
        url = f"udpin:127.0.0.1:{tried[-1]}"
        sim = Sim(cmd(url), stops.pass_fds)
        if sim.started(stops=stops):
            return sim, tried[-1]
        failed = sim.failed("before gdm-fly started")  # no vehicle for gdm-fly to wait 15 s for
        if not sim.refused_a_held(url):
            raise failed
        if len(tried) == PORT_TRIES:
            raise sim.failed(f"before gdm-fly started (UDP ports {', '.join(map(str, tried))} tried, each taken "
                             "by another process before gdm-sim bound it)")
        sys.stderr.write(f"gdm-demo: sim: UDP port {tried[-1]} was taken since gdm-demo picked it; trying another\n")


def build_parser() -> ArgumentParser:
    p = ArgumentParser(prog="gdm-demo", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="demo", help="output directory (default ./demo)")
    p.add_argument("--model", help="fly this model.pt (default: the shipped all-types policy train/models/fast_all.pt)")
    p.add_argument("--train", action="store_true", help="train a policy first with train/configs/fast.toml")
    p.add_argument("--episodes", type=int, help="--train: training episodes (default: fast.toml's, 3000)")
    p.add_argument("--gas", default="neutral", help="gas type simulated (and trained on, with --train); default neutral")
    p.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot")
    p.add_argument("--seed", type=int, default=1, help="the simulated plume's seed")
    p.add_argument("--speedup", type=float, default=10.0, help="simulator speed-up (default 10)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the demo already in --out (without it, an --out holding one is refused)")
    p.add_argument("--json", action="store_true")
    return p


def _demo(argv: list[str] | None, stops: Stops) -> int:
    a = build_parser().parse_args(argv)
    # checked here, not left to the subcommands (a bad gas was a 15 s heartbeat wait, then "map failed")
    parse_gas(a.gas)
    check_seed("--seed", a.seed)
    if not (math.isfinite(a.speedup) and 0 < a.speedup <= 1000):
        raise ConfigError("--speedup", a.speedup, "a number in (0, 1000]")
    if a.episodes is not None and a.episodes <= 0:
        raise ConfigError("--episodes", a.episodes, "an integer > 0")
    if a.train and a.model is not None:  # the trained policy is flown: the --model would be ignored
        raise ConfigError("--model", a.model, "no --model with --train (the demo flies the policy it trains)")
    if not a.train and a.episodes is not None:
        raise ConfigError("--episodes", a.episodes, "no --episodes without --train (they are the training's)")
    require_extra("train", "torch", "onnx")
    model_pt = None  # with --train, the training's
    if not a.train:
        model_pt = Path(a.model) if a.model else SHIPPED
        if not model_pt.exists():
            raise InputFileError(model_pt, "model not found (use --train to make one)")
        check_model(model_pt)
    out = Path(a.out)
    if not a.train:  # a --model named as one of the demo's outputs would be removed by --overwrite, or replaced
        refuse_an_input_as_output([("--out", out / n) for n in _outputs(False)], [("--model", model_pt)])
    refuse_a_demo_in(out, a.train, a.overwrite, sys.argv[1:] if argv is None else argv)
    # the --out's run.lock, held to the end (created with the --out): a second gdm-demo on it, started since
    # the check, wrote the same files as this one's steps, each over the other's (BusyError, exit 2, instead).
    # Each step shares it (Stops.pass_fds): after a kill -9 of gdm-demo it lasts until they have all ended
    from train.runlock import hold

    with hold(out, "gdm-demo") as lock:
        stops.pass_fds = () if lock is None else (lock,)
        return _demo_in(a, out, model_pt, stops)


def _demo_in(a, out: Path, model_pt: Path | None, stops: Stops) -> int:
    """The steps, into ``out`` (its run.lock held); ``model_pt`` None with --train."""
    clear_a_demo_in(out, a.train)  # --overwrite: nothing of the previous demo is left to be taken for this one's
    t0 = time.perf_counter()
    res: dict = {}
    if a.train:
        episodes = [] if a.episodes is None else ["--episodes", str(a.episodes)]
        res["train"] = _run("train", _cmd("train.train_cli", "--config", "fast", "--gas", a.gas, *episodes,
                                          "--out", str(out / "train"), "--json", "--no-progress"), 3600, stops)
        model_pt = out / "train" / "model.pt"
    res["export"] = _run("export", _cmd("export.cli", str(model_pt), "-o", str(out / "model.onnx"), "--json"), 600,
                         stops)
    truth = out / "truth.json"
    sim = flying = None
    try:  # the sim started within it: whatever ends gdm-demo from then on stops it (in its session, nothing else would)
        sim, port = _start_sim(lambda url: _cmd("firmware_sim.cli", "--connection", url, "--autopilot", a.autopilot,
                                                "--gas", a.gas, "--grid-size", str(GRID), "--seed", str(a.seed),
                                                "--speedup", str(a.speedup), "--truth-out", str(truth)), stops)
        flying = stops.start(_cmd("gdm_edge.fly_cli", "--connection", f"udpout:127.0.0.1:{port}", "--model",
                                  str(out / "model.onnx"), "--grid-size", str(GRID), "--log",
                                  str(out / "flight.jsonl"), "--json"), stdout=subprocess.PIPE, text=True)
        fly = _finish("fly", flying, 900, sim, stops)  # a stop signal is passed on: gdm-fly lands, then ends
        sys.stderr.write(f"gdm-demo: fly: exit {fly.returncode}\n")
        if sim.proc.poll() is not None:  # it ended as the flight did, before it was stopped
            raise sim.failed("before gdm-fly's flight ended")
    finally:
        if sim is not None:  # only once gdm-fly has ended (_finish): the vehicle it lands is the sim's
            sim.stop()
    # gdm-fly: 0 the mission completed, 1 it was aborted (its log, footer and JSON say why) or it failed
    # before any flight (no JSON, no log), 2 bad input: only a flight it reports is mapped
    fly_code = _exit_code(fly.returncode)
    res["fly"] = _last_json(fly.stdout) if fly_code in (EXIT_OK, EXIT_FAILURE) else None
    if res["fly"] is None:
        raise StepFailed("fly", fly_code, ": no flight to map")
    if not res["fly"].get("samples"):  # aborted before its first sample, or flown with every reading missing
        ended = f"was aborted ({res['fly']['aborted']})" if res["fly"].get("aborted") else "took no gas sample"
        raise StepFailed("fly", fly_code or EXIT_FAILURE, f": the mission {ended} before its first gas sample: "
                                                         "no flight to map")
    # a flight a stop signal ended is mapped too: it is what the stop gave (a stop during the map ends it)
    res["map"] = _run("map", _cmd("gdm_edge.map_cli", str(out / "flight.jsonl"), "--truth", str(truth), "-o",
                                  str(out / "map.png"), "--json"), 300, stops, after_a_stop=True)
    res["wall_s"] = round(time.perf_counter() - t0, 1)
    res["out"] = str(out)

    def human(r: dict) -> str:
        f, m = r["fly"], r["map"]
        lines = [f"demo in {r['wall_s']} s -> {r['out']}/"]
        if "train" in r:
            lines.append(f"  trained {r['train']['episodes']} episodes in {r['train']['wall_s']:.0f} s")
        lines.append(f"  exported {r['export']['onnx']}: parity max |dQ| {r['export']['parity']['max_abs_diff']:.1e}, "
                     f"argmax agreement {100 * r['export']['parity']['argmax_agreement']:.1f} %")
        lines.append(f"  flew {a.autopilot}: {f.get('samples')} samples, {f.get('unique_cells')} cells, aborted={f.get('aborted')}")
        lines.append(f"  map: MSE {m.get('mse', float('nan')):.3f} against the truth -> {m.get('png')}")
        return "\n".join(lines)

    emit(res, a.json, human)
    stops.check()  # stopped: exit 130, its flight mapped
    return fly_code  # 0, or 1 for the aborted mission mapped


def main(argv: list[str] | None = None) -> int:
    stops = Stops()
    try:
        with stops.installed():
            return _demo(argv, stops)
    except StepFailed as e:  # one line, and the step's own exit code: 2 for its refused input, as a usage error
        stops.check()  # a step a stop signal ended (gdm-train's 130, gdm-fly's flight with no sample): exit 130
        sys.stderr.write(f"gdm-demo: {'error' if e.code == EXIT_USAGE else 'failed'}: {e}\n")
        return e.code


cli = entry(main, "gdm-demo")
