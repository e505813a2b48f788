"""The README's commands, run as written (a script, as a user pastes them), so that the README stays true."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def readme_block(after: str) -> str:
    """The first ```bash block after the line ending with ``after``."""
    text = (ROOT / "README.md").read_text()
    rest = text[text.index(after):]
    start = rest.index("```bash\n") + len("```bash\n")
    return rest[start:rest.index("```", start)]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_the_by_hand_block_runs_as_a_script(tmp_path):
    """Train, export, sim, fly, stop the sim, map: in a non-interactive shell, where a background job
    ignores SIGINT (the block once stopped the sim with `kill -INT %1`, which a script's sim ignores)
    and `kill` does not wait (the map once raced the sim's writing of truth.json).  The one changes:
    a free port instead of 14550 and 32 training episodes instead of the preset's 3000."""
    block = readme_block("The same, by hand:")
    assert "14550" in block and "gdm-train --config fast " in block
    script = block.replace("14550", str(free_udp_port())).replace("gdm-train --config fast ", "gdm-train --config fast --episodes 32 ")
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    out, err = tmp_path / "stdout", tmp_path / "stderr"
    # output to files, not pipes: a background job the block failed to stop would hold a pipe open
    # (and the wait with it); its own session, so that whatever it left running is stopped here
    with out.open("w") as o, err.open("w") as e:
        proc = subprocess.Popen(["bash", "-e", "-c", script], cwd=tmp_path, env=env, stdout=o, stderr=e,
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=600)
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
    stdout, stderr = out.read_text(), err.read_text()
    assert rc == 0, (stdout[-2000:], stderr[-3000:])
    assert (tmp_path / "map.png").stat().st_size > 0 and (tmp_path / "runs" / "neutral" / "model.pt").is_file()
    truth = json.loads((tmp_path / "truth.json").read_text())
    assert truth["format"] == "gdm-sim-truth/1" and not truth["crashes"]
    assert "mse:" in stdout and "completed, landed" in stdout
