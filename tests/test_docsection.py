"""Generated Markdown sections: replacement in place, and writers side by side keep every section."""

import multiprocessing as mp

from train.docsection import replace_section


def test_replace_keeps_the_rest_and_replaces_in_place(tmp_path):
    f = tmp_path / "R.md"
    f.write_text("# Results\n\nhand-written intro\n")
    replace_section(f, "a", "first", title="Results")
    replace_section(f, "b", "second")
    replace_section(f, "a", "first, again")
    text = f.read_text()
    assert text.startswith("# Results\n\nhand-written intro\n")
    assert "first, again" in text and "first\n" not in text.replace("first, again", "")
    assert text.index("BEGIN a ") < text.index("BEGIN b ")  # a kept its place
    assert text.count("BEGIN a ") == 1


def _writer(path: str, who: int, n: int) -> None:
    for k in range(n):
        replace_section(path, f"w{who}-{k}", f"body {who} {k} " + "x" * 2000)


def test_writers_side_by_side_lose_no_section(tmp_path):
    f = tmp_path / "R.md"
    f.write_text("# Results\n")
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(str(f), w, 40)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    text = f.read_text()
    missing = [(w, k) for w in range(3) for k in range(40) if f"<!-- END w{w}-{k} -->" not in text]
    assert missing == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R.md"]  # and no lock file left beside it


def test_a_section_leaves_no_lock_file_beside_the_report(tmp_path):
    """RESULTS.md.lock stayed beside every report (docs/, the user's notes.md); now it is removed on release,
    one an older version or a writer killed with -9 left too."""
    f = tmp_path / "R.md"
    (tmp_path / "R.md.lock").write_text("")
    replace_section(f, "a", "first", title="Results")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["R.md"]


def test_a_writer_waiting_on_a_removed_lock_locks_afresh(tmp_path, monkeypatch):
    """The removal is safe: a writer that opened the lock file before its holder removed it gets the lock of
    a file no longer there, sees so and locks the path's new one; while it holds that, nobody else can."""
    import fcntl
    import threading

    from train.docsection import _locked

    f = tmp_path / "R.md"
    lock = tmp_path / "R.md.lock"
    real = fcntl.flock
    waiting, inside, leave = threading.Event(), threading.Event(), threading.Event()
    calls = []

    def flock(fd, op):
        if threading.current_thread().name == "second" and op == fcntl.LOCK_EX:
            calls.append(op)
            waiting.set()  # its lock file is open: about to wait for the holder
        return real(fd, op)

    monkeypatch.setattr(fcntl, "flock", flock)

    def second():
        with _locked(f):
            inside.set()
            leave.wait(60)

    t = threading.Thread(target=second, name="second")
    with _locked(f):
        t.start()
        assert waiting.wait(60)
    assert inside.wait(60)
    assert len(calls) == 2  # the first lock was of the removed file: taken again on the new one
    with open(lock, "a") as fh:  # the path's lock file now is the one it holds
        try:
            real(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            held_by_another = False
        except BlockingIOError:
            held_by_another = True
    leave.set()
    t.join(60)
    assert held_by_another and not lock.exists()
