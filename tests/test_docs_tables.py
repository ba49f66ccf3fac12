"""
The messages and exit codes the documentation quotes in its tables are the ones produced. A table that quotes them
(a cell saying `exit code N` or `error:`) declares, in its `docs-test` marker, what produces each row
(`tests/helpers/docs.py`): a `vitas-hf` command (run here in-process, on the marker's fixtures), `python: EXPRESSION`
(whose exception is the message), `test: tests/FILE.py[::NAME]` (a test of its own checks it) or `skip: REASON`. The
row's first quoted text must be in what its producer printed, and its exit code the first one the row states (or N,
where the producer starts with `exit N:`, for a row whose exit code is about another of its cases).
"""

from __future__ import annotations

import logging
import re
import shlex
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from transformers.utils import logging as transformers_logging

from tests.helpers.docs import REPOSITORY, Marker, Table, document_tables, documents, message_pattern
from tests.helpers.docs_fixtures import prepare, write_opencv_calibration

MARKERS_KEPT_HERE = {
    ("docs/camera.md", "input"): """
fixtures: tiny_model pair camera_inputs
row: calibration for another image size => vitas-hf predict --model {tiny_model} --calibration calib.txt --left small_left.png --right small_right.png --output o
row: `R` not a rotation => python: read_calibration(write_opencv_calibration("stereo.yaml", R=np.diag([1.0, 1.0, 0.0])))
row: zero baseline => python: read_calibration(write_opencv_calibration("stereo.yaml", T=np.zeros((3, 1))))
row: right camera on the left => python: read_calibration(write_opencv_calibration("stereo.yaml", T=np.array([[60.0], [0], [0]])))
row: a vertical rig => python: read_calibration(write_opencv_calibration("stereo.yaml", T=np.array([[0.0], [-60], [0]])))
row: a missing or malformed key => python: read_calibration(write_opencv_calibration("stereo.yaml", K1=None))
row: an OpenCV file without a unit => python: read_calibration(write_opencv_calibration("stereo.yaml", unit=None))
row: an unknown file => python: open("notes.txt", "w").write("hello"); read_calibration("notes.txt")
row: a file the parser cannot read => test: tests/camera/test_formats.py::test_files_opencv_cannot_parse_are_one_line_errors_naming_the_file
row: a unit the format contradicts => python: read_calibration("calib.txt", baseline_unit="m")
row: a lone ROS `camera_info` => test: tests/camera/test_formats.py::test_formats_not_supported_are_named_in_their_refusal
row: ROS files of different sizes => test: tests/camera/test_formats.py::test_every_image_size_a_calibration_states_is_enforced
row: a format that is not supported => test: tests/camera/test_formats.py::test_formats_not_supported_are_named_in_their_refusal
row: a second file with a one-file format => python: open("extrinsics.yml", "w").write("%YAML:1.0"); read_calibration("calib.txt", second_path="extrinsics.yml")
row: an implausible baseline, a principal point => test: tests/camera/test_calibration.py::test_an_implausible_baseline_warns_and_a_plausible_one_does_not
row: videos of different lengths or sizes => vitas-hf predict --model {tiny_model} --left-video left.mp4 --right-video right.mp4 --output o
row: a video that cannot be read => exit 2: vitas-hf predict --model {tiny_model} --left-video clip.mp4 --right-video clip.mp4 --output o
row: an existing PLY => vitas-hf predict --model {tiny_model} --calibration examples/data/motorcycle/calib.txt --save-ply --left examples/data/motorcycle/im0.png --right examples/data/motorcycle/im1.png --output out
row: `--save-ply` without `--calibration` => vitas-hf predict --model {tiny_model} --save-ply --left left.png --right right.png --output o
""",
}
"""
The markers of tables in documents another change is rewriting (docs/camera.md), by document and first header
cell, in the syntax of a marker in the document: to be moved there.
"""


def _with_kept_marker(table: Table) -> Table:
    kept = MARKERS_KEPT_HERE.get((table.path, table.header[0]))
    return Table(table.path, table.line, table.header, table.rows, Marker.parse(kept, table.id)) if kept else table


TABLES = [_with_kept_marker(table) for path in documents() for table in document_tables(path)]

QUOTES_MESSAGES = re.compile(r"exit code \d|error:")

KNOWN_DRIFT: dict[str, str] = {}
"""Rows whose documented message the code does not print yet, with why: expected to fail until the code is fixed."""


def _producer_of(table: Table, row: tuple[str, ...]) -> str | None:
    """The producer the table's marker declares for `row` (the declaration whose text starts its first cell)."""
    matches = [producer for first, producer in table.marker.rows() if row[0].startswith(first)]
    assert len(matches) <= 1, f"{table.id}: {len(matches)} docs-test rows match {row[0]!r}"
    return matches[0] if matches else None


def _rows() -> list:
    params = []
    for table in TABLES:
        for number, row in enumerate(table.rows):
            producer = _producer_of(table, row)
            if producer is None or producer.startswith(("test:", "skip:")):
                continue
            drift = next((reason for first, reason in KNOWN_DRIFT.items() if row[0].startswith(first)), None)
            marks = [pytest.mark.xfail(reason=drift, strict=True)] if drift else []
            params.append(pytest.param(table, row, producer, id=f"{table.id} row {number + 1}", marks=marks))
    return params


@pytest.fixture(scope="module")
def table_inputs(tmp_path_factory) -> dict[str, tuple[Path, dict[str, str]]]:
    """Each table's fixtures, prepared once (every row runs in a folder of its own that links to them)."""
    prepared = {}
    for table in TABLES:
        if table.marker.rows():
            folder = tmp_path_factory.mktemp("table")
            prepared[table.id] = folder, prepare(folder, table.marker.fixtures, table.id)
    return prepared


def _vitas_hf(command: str) -> int:
    """Runs one `vitas-hf ...` command line in this process, as the console script does; returns its exit code."""
    from vitas_hf.cli import main

    arguments = shlex.split(command)
    assert arguments[0] == "vitas-hf", f"not a vitas-hf command: {command}"
    try:
        return main(arguments[1:])
    except SystemExit as exit:
        return exit.code if isinstance(exit.code, int) else 1


def _python(expression: str) -> int:
    """Runs a line of Python with the package's names; an exception is printed as a traceback's last line ends."""
    import vitas_hf
    from vitas_hf.camera import read_calibration

    namespace = {name: getattr(vitas_hf, name) for name in vitas_hf.__all__}
    namespace |= {"np": np, "torch": torch, "read_calibration": read_calibration}
    namespace |= {"write_opencv_calibration": write_opencv_calibration}
    try:
        exec(compile(expression, "<docs-test>", "exec"), namespace)
    except Exception as error:  # noqa: BLE001 - the message is what the table quotes
        print(f"{type(error).__name__}: {error}")
        return 1
    return 0


@pytest.mark.parametrize(("table", "row", "producer"), _rows())
def test_the_row_is_what_its_command_gives(table, row, producer, table_inputs, tmp_path, monkeypatch, capsys, caplog):
    shared, placeholders = table_inputs[table.id]
    stated = re.match(r"exit (\d+): ", producer)
    producer = producer[stated.end() :] if stated else producer
    if "--device cuda" in producer and torch.cuda.is_available():
        pytest.skip("this row is about a machine without CUDA")
    for entry in shared.iterdir():
        (tmp_path / entry.name).symlink_to(entry)
    monkeypatch.chdir(tmp_path)
    caplog.set_level(logging.WARNING)
    transformers_logging.warning_once.cache_clear()  # a warning given once already in this process, by another test
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if producer.startswith("python:"):
            code = _python(producer.removeprefix("python:").strip())
        else:
            for command in producer.format(**placeholders).split(" ; "):
                code = _vitas_hf(command)
    captured = capsys.readouterr()
    output = "\n".join([captured.out, captured.err, caplog.text, *(str(warning.message) for warning in caught)])
    quoted = re.findall(r"`([^`]+)`", row[1])
    assert quoted, f"{table.id}: the row {row[0]!r} quotes no message"
    assert message_pattern(quoted[0]).search(output), f"{row[0]}: expected {quoted[0]!r}, got:\n{output}"
    stated = stated or re.search(r"exit code (\d+)", row[1])
    if stated:
        assert code == int(stated.group(1)), f"{row[0]}: exit code {code}, the table says {stated.group(1)}"


def test_every_row_of_a_table_that_quotes_messages_says_what_produces_it():
    for table in TABLES:
        if not any(QUOTES_MESSAGES.search(" ".join(row)) for row in table.rows):
            continue
        missing = [row[0] for row in table.rows if _producer_of(table, row) is None]
        assert not missing, f"{table.id}: rows without a docs-test row: producer: {missing}"
        stale = [first for first, _ in table.marker.rows() if not any(row[0].startswith(first) for row in table.rows)]
        assert not stale, f"{table.id}: docs-test rows that match no row: {stale}"


def test_the_tests_a_table_names_exist():
    for table in TABLES:
        for first, producer in table.marker.rows():
            if not producer.startswith("test:"):
                continue
            path, _, name = producer.removeprefix("test:").strip().partition("::")
            assert (REPOSITORY / path).is_file(), f"{table.id} ({first}): no test file {path}"
            if name:
                assert f"def {name}(" in (REPOSITORY / path).read_text(), f"{table.id} ({first}): no test {name}"


SUMMARY = re.compile(r"`(N written, M failed[^`]*)`")


def test_the_summary_line_quoted_in_inference_md_is_the_one_printed(tmp_path, capsys, monkeypatch):
    """docs/inference.md's summary format, optional parts in brackets, against what two predict runs print."""
    quoted = SUMMARY.search((REPOSITORY / "docs/inference.md").read_text()).group(1)
    placeholders = {"N": r"\d+", "M": r"\d+", "K": r"\d+", "T": r"[\d.]+", "R": r"[\d.]+", "P": r"\d+"}
    pattern = re.escape(quoted).replace(r"\[", "(?:").replace(r"\]", ")?").replace("<output>", r"\S+")
    for letter, number in placeholders.items():
        pattern = re.sub(rf"\b{letter}\b", number.replace("\\", "\\\\"), pattern)
    prepare(tmp_path, ["tiny_model", "stereo_folders"], "docs/inference.md")
    monkeypatch.chdir(tmp_path)
    arguments = "vitas-hf predict --model tiny_model --left data/left --right data/right --output out"
    assert _vitas_hf(arguments) == 0
    (tmp_path / "out" / "b_disp.pfm").unlink()
    assert _vitas_hf(arguments + " --skip-existing") == 0
    printed = [line for line in capsys.readouterr().out.splitlines() if " written, " in line]
    assert len(printed) == 2 and all(re.fullmatch(pattern, line) for line in printed), (quoted, printed)
    assert "1 skipped (done before)" in printed[1]
