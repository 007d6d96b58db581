"""Writing tables into the markdown files of ``docs/`` without touching the other parts.

``docs/results.md`` and ``docs/benchmarks.md`` are shared: each contributor owns
``## <section>`` blocks, and a results table can hold rows written by different scripts.
These helpers replace exactly one section or one table row and leave the rest of the file
as it is.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["replace_section", "upsert_table_row"]


def _read(path: Path, title: str) -> list[str]:
    if path.exists():
        return path.read_text().splitlines()
    return [f"# {title}", ""]


def _section_bounds(lines: list[str], heading: str) -> tuple[int, int] | None:
    head = f"## {heading}"
    for i, line in enumerate(lines):
        if line.strip() == head:
            j = i + 1
            while j < len(lines) and not lines[j].startswith("## ") and not lines[j].startswith("# "):
                j += 1
            return i, j
    return None


def replace_section(path: str | Path, heading: str, body: str, *, title: str = "Results") -> None:
    """Replace (or append) the ``## heading`` block of a markdown file with ``body``.

    The block runs from its heading to the next ``#``/``##`` heading. A missing file is
    created with ``# title`` on top.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "r.md")
        >>> replace_section(p, "Mine", "one")
        >>> replace_section(p, "Mine", "two")
        >>> print(open(p).read().strip())
        # Results
        <BLANKLINE>
        ## Mine
        <BLANKLINE>
        two
    """
    path = Path(path)
    lines = _read(path, title)
    block = [f"## {heading}", "", *body.strip("\n").splitlines(), ""]
    bounds = _section_bounds(lines, heading)
    if bounds is None:
        if lines and lines[-1].strip():
            lines.append("")
        lines += block
    else:
        i, j = bounds
        lines[i:j] = block
    path.write_text("\n".join(lines).rstrip("\n") + "\n")


def upsert_table_row(
    path: str | Path,
    heading: str,
    header: str,
    row: str,
    *,
    note: str | None = None,
    intro: str = "",
    title: str = "Results",
) -> None:
    """Insert or replace one row of the table in section ``## heading``.

    The row is identified by its first cell (``"| Random actions |"``); other rows are kept.
    A missing section is created with ``intro``, the ``header`` line and its separator. An
    optional ``note`` (a ``- ...`` line under the table, identified by its text up to the
    first ``:``) is inserted or replaced the same way.

    Example:
        >>> import tempfile, os
        >>> p = os.path.join(tempfile.mkdtemp(), "r.md")
        >>> upsert_table_row(p, "T", "| method | A |", "| Random | 1 |")
        >>> upsert_table_row(p, "T", "| method | A |", "| SFL | 9 |")
        >>> upsert_table_row(p, "T", "| method | A |", "| Random | 2 |")
        >>> [l for l in open(p).read().splitlines() if l.startswith("| ") and "-" not in l]
        ['| method | A |', '| Random | 2 |', '| SFL | 9 |']
    """
    path = Path(path)
    lines = _read(path, title)
    key = row.split("|")[1].strip()
    bounds = _section_bounds(lines, heading)
    if bounds is None:
        ncols = header.count("|") - 1
        sep = "|" + "---|" * ncols
        body = ([intro, ""] if intro else []) + [header, sep]
        if lines and lines[-1].strip():
            lines.append("")
        lines += [f"## {heading}", "", *body, ""]
        bounds = _section_bounds(lines, heading)
    i, j = bounds
    section = lines[i:j]
    table_idx = [k for k, line in enumerate(section) if line.startswith("|")]
    if not table_idx:
        ncols = header.count("|") - 1
        section[1:1] = ["", header, "|" + "---|" * ncols]
        table_idx = [k for k, line in enumerate(section) if line.startswith("|")]
    replaced = False
    for k in table_idx[2:]:
        if section[k].split("|")[1].strip() == key:
            section[k] = row
            replaced = True
            break
    if not replaced:
        section.insert(table_idx[-1] + 1, row)
    if note is not None:
        note_key = note.split(":")[0]
        for k, line in enumerate(section):
            if line.startswith("- ") and line.split(":")[0] == note_key:
                section[k] = note
                break
        else:
            last = max(k for k, line in enumerate(section) if line.startswith("|"))
            # notes go after the table and any earlier notes
            k = last + 1
            if k < len(section) and not section[k].strip():
                k += 1
            while k < len(section) and section[k].startswith("- "):
                k += 1
            if k == last + 1:
                section.insert(k, "")
                k += 1
            section.insert(k, note)
    if section[-1].strip():
        section.append("")
    lines[i:j] = section
    path.write_text("\n".join(lines).rstrip("\n") + "\n")
