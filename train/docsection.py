"""Replace a generated section of a Markdown file between BEGIN/END markers."""

from __future__ import annotations

from pathlib import Path


def replace_section(path: str | Path, name: str, body: str, title: str | None = None) -> None:
    path = Path(path)
    begin, end = f"<!-- BEGIN {name} (generated; do not edit) -->", f"<!-- END {name} -->"
    text = path.read_text() if path.exists() else (f"# {title}\n\n" if title else "")
    block = f"{begin}\n{body.rstrip()}\n{end}"
    if begin in text and end in text:
        pre, rest = text.split(begin, 1)
        _, post = rest.split(end, 1)
        text = pre + block + post
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    path.write_text(text)
