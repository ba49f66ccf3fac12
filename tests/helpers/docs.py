"""
The code blocks and tables of the documentation, and the `docs-test` markers that say how the suite runs them
(`tests/test_docs.py`, `tests/test_docs_tables.py`).

A marker is an HTML comment, invisible on a rendered page, on the lines just before a fenced block or a table:

    <!-- docs-test: skip: needs 4 GPUs -->

    <!-- docs-test
    fixtures: tiny_model pair
    substitute: path/to/vitastereo => {tiny_model}
    -->

One directive per line (or one after `docs-test:` on a single line), `name: value`:

- `skip: REASON`: not run, for the reason given (a GPU, a dataset that is not in the repository, hours of training).
- `fixtures: NAME ...`: inputs prepared in the block's folder before it runs (`tests/helpers/docs_fixtures.py`); each
  gives `{placeholders}` for the substitutions.
- `substitute: OLD => NEW`: replaces the text OLD of the block by NEW (after its placeholders are filled) before it
  runs; OLD must occur in the block, so a substitution that no longer applies fails.
- `setup: PYTHON`: a line of Python run before a Python block, for the names the block says (in a comment) it takes
  from elsewhere.
- `expect: TEXT`: the output of a shell block holds TEXT (`<...>` in it matches anything).
- `slow: REASON`: runs outside the fast loop (`pytest -m "not slow"`).
- `row: FIRST CELL => PRODUCER` (tables): the row whose first cell starts with FIRST CELL is produced by PRODUCER
  (see `tests/test_docs_tables.py`).

A block runs when its language is Python or a shell; a runnable block without a marker runs as written.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "DOCUMENTS",
    "REPOSITORY",
    "SHELL_LANGUAGES",
    "Block",
    "Marker",
    "Table",
    "document_blocks",
    "document_tables",
    "documents",
    "message_pattern",
]

REPOSITORY = Path(__file__).resolve().parents[2]

DOCUMENTS = ("README.md", "docs/*.md", "models/*/README.md")
"""The documents whose blocks and tables the suite runs, as globs relative to the repository."""

SHELL_LANGUAGES = frozenset({"bash", "sh", "shell", "console"})
RUNNABLE_LANGUAGES = SHELL_LANGUAGES | {"python", "py", "pycon"}

MARKER = re.compile(r"<!--\s*docs-test\b:?(?P<body>.*?)-->", re.DOTALL)
FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})(?P<info>.*)$")
DIRECTIVES = ("skip", "fixtures", "substitute", "setup", "expect", "slow", "row")


@dataclass(frozen=True)
class Marker:
    """The directives of one `docs-test` comment, each name with its values in order."""

    directives: tuple[tuple[str, str], ...] = ()

    @classmethod
    def parse(cls, body: str, where: str) -> Marker:
        """Reads `name: value` lines; an unknown name or a line without a colon is an error naming `where`."""
        directives = []
        for line in body.strip().splitlines():
            line = line.strip()
            if not line:
                continue
            name, colon, value = line.partition(":")
            if not colon or name.strip() not in DIRECTIVES:
                raise ValueError(f"{where}: docs-test marker line {line!r} is not one of {', '.join(DIRECTIVES)}: ...")
            directives.append((name.strip(), value.strip()))
        return cls(tuple(directives))

    def values(self, name: str) -> list[str]:
        return [value for key, value in self.directives if key == name]

    def value(self, name: str) -> str | None:
        values = self.values(name)
        return values[-1] if values else None

    @property
    def skip(self) -> str | None:
        """The reason the block is not run, or None."""
        return self.value("skip")

    @property
    def fixtures(self) -> list[str]:
        return [name for value in self.values("fixtures") for name in value.split()]

    def substitutions(self) -> list[tuple[str, str]]:
        """The `OLD => NEW` pairs, in order."""
        pairs = []
        for value in self.values("substitute"):
            old, arrow, new = value.partition("=>")
            if not arrow:
                raise ValueError(f"substitute: {value!r} has no '=>'")
            pairs.append((old.strip(), new.strip()))
        return pairs

    def rows(self) -> list[tuple[str, str]]:
        """The `FIRST CELL => PRODUCER` pairs of a table's marker."""
        return [tuple(part.strip() for part in value.split("=>", 1)) for value in self.values("row")]


@dataclass(frozen=True)
class Block:
    """A fenced code block: where it starts (the fence's line, 1-based), its language and code, and its marker."""

    path: str
    line: int
    language: str
    code: str
    marker: Marker = field(default_factory=Marker)

    @property
    def id(self) -> str:
        return f"{self.path}:{self.line}"

    @property
    def runnable(self) -> bool:
        return self.language in RUNNABLE_LANGUAGES

    def substituted(self, placeholders: dict[str, str]) -> str:
        """The code with the marker's substitutions made; an OLD text that is not in the code is an error."""
        code = self.code
        for old, new in self.marker.substitutions():
            if old not in code:
                raise AssertionError(f"{self.id}: the marker substitutes {old!r}, which the block no longer holds")
            code = code.replace(old, new.format(**placeholders))
        return code


@dataclass(frozen=True)
class Table:
    """A Markdown table: where it starts, its rows (cells stripped, header and rule left out), and its marker."""

    path: str
    line: int
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    marker: Marker = field(default_factory=Marker)

    @property
    def id(self) -> str:
        return f"{self.path}:{self.line}"


def documents() -> list[Path]:
    """The documents of [`DOCUMENTS`], sorted."""
    return sorted({path for pattern in DOCUMENTS for path in REPOSITORY.glob(pattern)})


def _marker_before(lines: list[str], index: int, where: str) -> Marker:
    """The marker whose comment ends on the last non-blank line before `lines[index]`, or an empty one."""
    end = index - 1
    while end >= 0 and not lines[end].strip():
        end -= 1
    if end < 0 or not lines[end].rstrip().endswith("-->"):
        return Marker()
    start = end
    while start > 0 and "<!--" not in lines[start]:
        start -= 1
    match = MARKER.search("\n".join(lines[start : end + 1]))
    return Marker.parse(match.group("body"), where) if match else Marker()


def document_blocks(path: Path) -> list[Block]:
    """The fenced code blocks of one document (CommonMark fences: three or more backticks or tildes)."""
    relative = path.relative_to(REPOSITORY).as_posix()
    lines = path.read_text().splitlines()
    blocks, index = [], 0
    while index < len(lines):
        opening = FENCE.match(lines[index])
        if not opening:
            index += 1
            continue
        fence = opening.group("fence")
        closing = re.compile(rf"^ {{0,3}}{fence[0]}{{{len(fence)},}}\s*$")
        end = index + 1
        while end < len(lines) and not closing.match(lines[end]):
            end += 1
        if end == len(lines):
            raise ValueError(f"{relative}:{index + 1}: the code block opened here is never closed")
        where = f"{relative}:{index + 1}"
        language = opening.group("info").strip().split(" ")[0].lower()
        code = "\n".join(line.removeprefix(opening.group("indent")) for line in lines[index + 1 : end]) + "\n"
        blocks.append(Block(relative, index + 1, language, code, _marker_before(lines, index, where)))
        index = end + 1
    return blocks


def _cells(line: str) -> tuple[str, ...]:
    """The cells of a table row; `\\|` is a literal bar inside a cell."""
    cells = re.split(r"(?<!\\)\|", line.strip().strip("|"))
    return tuple(cell.strip().replace("\\|", "|") for cell in cells)


def document_tables(path: Path) -> list[Table]:
    """The tables of one document outside code blocks: a header row, a rule row (`|---|`), then rows."""
    relative = path.relative_to(REPOSITORY).as_posix()
    lines = path.read_text().splitlines()
    in_code = {
        line for block in document_blocks(path) for line in range(block.line, block.line + block.code.count("\n") + 2)
    }
    tables, index = [], 0
    while index + 1 < len(lines):
        header, rule = lines[index], lines[index + 1]
        if (
            index + 1 in in_code
            or not header.lstrip().startswith("|")
            or not re.fullmatch(r"\s*\|[\s:|-]+\|\s*", rule)
        ):
            index += 1
            continue
        end = index + 2
        while end < len(lines) and lines[end].lstrip().startswith("|"):
            end += 1
        where = f"{relative}:{index + 1}"
        rows = tuple(_cells(line) for line in lines[index + 2 : end])
        tables.append(Table(relative, index + 1, _cells(header), rows, _marker_before(lines, index, where)))
        index = end
    return tables


def message_pattern(quoted: str) -> re.Pattern:
    """
    A regular expression for a message as the docs quote it: `<...>` (a file, a folder, a number) and `...` (text
    left out) match any text, the rest literally.
    """
    parts = re.split(r"(<[^<>]*>|\.\.\.)", quoted)
    return re.compile("".join(".*?" if part == "..." or part.startswith("<") else re.escape(part) for part in parts))
