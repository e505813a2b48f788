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
