"""docs/results/README.md indexes every figure kept in the repository: each listed file exists,
each file there is listed, and each command is one a user can run (a `trepang` command line that
the CLI's own parser accepts, or a Makefile target)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from shared.cli import build_parser, is_closed_loop_policy_eval

REPO = Path(__file__).resolve().parents[2]
RESULTS = REPO / "docs" / "results"
INDEX = RESULTS / "README.md"


def index_rows() -> list[tuple[list[str], str]]:
    """(files, command) of each row of the index's table."""
    rows = []
    for line in INDEX.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")] if line.startswith("|") else []
        if len(cells) != 3 or cells[0] in ("file", "---"):
            continue
        files = re.findall(r"`([^`]+)`", cells[0])
        commands = re.findall(r"`([^`]+)`", cells[2])
        assert files and len(commands) == 1, f"a row names its files and one command: {line}"
        rows.append((files, commands[0]))
    return rows


def make_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z0-9_-]+):", (REPO / "Makefile").read_text(), re.MULTILINE))


def check_command(command: str) -> None:
    """Every `trepang ...` step parses with the CLI's parser; every `make X` names a target."""
    steps = [shlex.split(step) for step in command.split("&&")]
    assert any(s and s[0] in ("trepang", "make") for s in steps), f"no trepang or make command: {command}"
    for words in steps:
        if words[0] == "make":
            assert set(words[1:]) <= make_targets(), f"not a Makefile target: {command}"
        elif words[0] == "trepang":
            try:
                if is_closed_loop_policy_eval(words[1:]):
                    from evaluation.policy.cli import build_parser as closed_loop_parser

                    closed_loop_parser().parse_args(words[3:])
                else:
                    build_parser().parse_args(words[1:])
            except SystemExit as exc:
                pytest.fail(f"`trepang` refuses {' '.join(words)} (exit {exc.code})")


def test_every_listed_file_exists_and_every_file_is_listed():
    listed = [name for files, _ in index_rows() for name in files]
    assert len(listed) == len(set(listed)), "a file is listed twice"
    missing = [name for name in listed if not (RESULTS / name).is_file()]
    assert not missing, f"listed but not in docs/results/: {missing}"
    kept = {p.relative_to(RESULTS).as_posix() for p in RESULTS.rglob("*") if p.is_file()} - {"README.md"}
    assert kept - set(listed) == set(), f"in docs/results/ but not in its index: {sorted(kept - set(listed))}"


def test_every_command_is_a_real_command():
    rows = index_rows()
    assert rows
    for _, command in rows:
        check_command(command)


def test_the_check_refuses_a_command_that_does_not_exist():
    with pytest.raises(pytest.fail.Exception):
        check_command("trepang detector evaluate --model x.pt")
    with pytest.raises(AssertionError):
        check_command("make bench-nothing")
    with pytest.raises(AssertionError):
        check_command("python make_figure.py")


def test_the_docs_link_only_to_results_that_exist():
    pages = [REPO / "README.md", REPO / "CONTRIBUTING.md", REPO / "bench" / "RESULTS.md", *REPO.glob("docs/*.md")]
    broken = []
    for page in pages:
        for ref in re.findall(r"(?:docs/)?results/([\w./-]+\.(?:md|png|jpg|svg|json|jsonl))", page.read_text()):
            if not (RESULTS / ref).is_file():
                broken.append(f"{page.relative_to(REPO)}: results/{ref}")
    assert not broken, broken
