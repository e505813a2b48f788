"""One writer per output directory (train.runlock): a second gdm-train or gdm-experiment on a
directory another process holds stops at once, names the holder and writes nothing; the lock
dies with its holder, however it ends."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from gdm_edge.errors import BusyError, InputFileError
from train.experiment import main as experiment_main
from train.runlock import LOCK, hold, holder

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "train" / "configs" / "experiment_smoke.toml"
HOLD = ("import sys, time; from pathlib import Path; from train.runlock import hold; "
        "cm = hold(Path(sys.argv[1]), 'gdm-experiment', workers=3, engine='local'); cm.__enter__(); "
        "print('held', flush=True); time.sleep(600)")

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="no flock on Windows: nothing is locked there")


@pytest.fixture
def held(tmp_path):
    """``tmp_path/out`` held by another process (pid, 3 workers), killed -9 at the end."""
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert p.stdout.readline().strip() == "held"
    yield out, p
    p.kill()
    p.wait()


def snapshot(d: Path) -> list:
    return sorted((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in d.rglob("*"))


def test_gdm_train_on_a_held_directory_is_exit_2_naming_the_holder(held):
    out, p = held
    (out / "metrics.csv").write_text("episode\n1\n")
    before = snapshot(out)
    r = subprocess.run([sys.executable, "-c", "from train.train_cli import cli; cli()", "--out", str(out),
                        "--episodes", "4"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 2
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith(f"gdm-train: error: {out} is in use by gdm-experiment (pid {p.pid}, 3 workers, local engine) since ")
    assert line.endswith(f"; wait for it to finish, or stop it with `kill {p.pid}`")
    assert snapshot(out) == before  # nothing written, the holder's record kept


def test_status_names_the_running_command_and_takes_its_worker_count(held, capsys):
    out, p = held
    assert experiment_main([str(SMOKE), "--out", str(out), "--status", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["running"].startswith(f"gdm-experiment (pid {p.pid}, 3 workers, local engine) since ")
    assert holder(out)["workers"] == 3
    with pytest.raises(BusyError) as e:  # and a second run of the grid is refused
        experiment_main([str(SMOKE), "--out", str(out), "--workers", "1"])
    assert e.value.pid == p.pid
    assert sorted(x.name for x in out.iterdir()) == [LOCK]


def test_the_lock_dies_with_its_holder_even_by_kill_9(held):
    out, p = held
    assert holder(out)["pid"] == p.pid
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert holder(out) is None  # no stale lock, though the file stays
    with hold(out, "gdm-train"):
        assert holder(out)["pid"] == os.getpid()  # flock is per open file: even its own process sees it held
    assert (out / LOCK).read_text() == ""  # released and cleared


def test_a_lock_its_holder_gave_a_child_outlives_it_and_the_refusal_says_so(tmp_path):
    """gdm-demo gives its steps its run.lock (pass_fds): killed -9, it leaves its record naming it, and the
    lock held by the steps, still finishing. The refusal named the dead pid to `kill`; it says to wait."""
    out = tmp_path / "out"
    code = ("import subprocess, sys, time; from pathlib import Path; from train.runlock import hold; "
            "cm = hold(Path(sys.argv[1]), 'gdm-demo'); fd = cm.__enter__(); "
            "c = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(600)'], pass_fds=(fd,)); "
            "print(c.pid, flush=True); time.sleep(600)")
    p = subprocess.Popen([sys.executable, "-c", code, str(out)], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    step = int(p.stdout.readline())
    try:
        p.kill()
        p.wait()
        with pytest.raises(BusyError) as e, hold(out, "gdm-train"):
            pytest.fail("the block ran on a held directory")
        assert str(e.value).startswith(f"{out} is in use by gdm-demo (pid {p.pid}, ended; the processes it started "
                                       "still finishing) since "), e.value
        assert str(e.value).endswith("; wait for them to finish") and e.value.pid is None, e.value
    finally:
        os.kill(step, signal.SIGKILL)
    deadline = time.monotonic() + 60  # a hang guard: the kernel closes its descriptors as it dies
    while holder(out) is not None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert holder(out) is None


def test_a_failed_command_leaves_no_directory_it_created(tmp_path):
    fresh = tmp_path / "fresh"
    r = subprocess.run([sys.executable, "-c", "from train.train_cli import cli; cli()", "--out", str(fresh), "--resume"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 2 and "checkpoint" in r.stderr
    assert not fresh.exists()
    kept = tmp_path / "kept"
    kept.mkdir()
    with pytest.raises(RuntimeError), hold(kept, "gdm-train"):
        raise RuntimeError("boom")
    assert kept.is_dir()  # it was there before: kept


def test_with_no_flock_the_directory_is_still_made_and_checked(tmp_path, monkeypatch):
    """Where there is no fcntl (Windows) nothing is locked, and the --out was neither made nor checked:
    gdm-demo's --out AFILE was refused only later, by gdm-export, after torch's import."""
    monkeypatch.setitem(sys.modules, "fcntl", None)  # import fcntl: ImportError, as on Windows
    with hold(tmp_path / "new" / "out", "gdm-demo") as lock:  # no descriptor for gdm-demo's steps to share
        assert (tmp_path / "new" / "out").is_dir() and not (tmp_path / "new" / "out" / LOCK).exists()
        assert lock is None
    (tmp_path / "afile").write_text("a user's file\n")
    with pytest.raises(InputFileError, match="not usable as an output directory"), hold(tmp_path / "afile", "gdm-demo"):
        pytest.fail("the block ran on a file")


@pytest.mark.parametrize("cli", ["train.train_cli", "train.experiment"])
def test_an_output_path_that_cannot_be_a_directory_is_one_line_exit_2(tmp_path, cli):
    """A file of that name, or under a file: the mkdir's OSError was a traceback (both commands)."""
    (tmp_path / "afile").write_text("a user's file\n")
    args = ["--episodes", "2"] if cli == "train.train_cli" else [str(SMOKE)]
    for out, why in ((tmp_path / "afile", "File exists"), (tmp_path / "afile" / "sub", "Not a directory")):
        r = subprocess.run([sys.executable, "-c", f"from {cli} import cli; cli()", *args, "--out", str(out)],
                           capture_output=True, text=True, cwd=ROOT, timeout=300)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1, r.stderr
        assert f"{out}: not usable as an output directory ({why})" in lines[0]
    assert (tmp_path / "afile").read_text() == "a user's file\n"  # nothing lost
