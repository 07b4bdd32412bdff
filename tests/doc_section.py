"""Writes one generated section of a Markdown file in place, between the markers
`<!-- NAME:begin -->` and `<!-- NAME:end -->`, keeping everything else (docs/reliability.md holds
the hostile-input suite's table and the fault matrix's, each written by its own script)."""
from pathlib import Path


def write_section(path, name, text):
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    block = f"{begin}\n{text.rstrip()}\n{end}\n"
    path = Path(path)
    old = path.read_text() if path.exists() else ""
    if begin in old and end in old:
        head, rest = old.split(begin, 1)
        tail = rest.split(end, 1)[1].lstrip("\n")
        path.write_text(head + block + tail)
    else:
        path.write_text(old + ("\n" if old else "") + block)
