"""The documentation still matches the code: every command it shows parses, every path and link exists.

Covers README.md, docs/*.md and deploy/README.md (links also in models/*/README.md). Nothing long
runs: ``paampc`` lines are parsed with the CLI's own argparse parser (``api.cli.build_parser``),
synopses included (``[--flag VALUE]``, ``a|b`` choices, ``[--x | --y]`` alternatives, placeholders
such as ``DIR`` or ``<id>``), and every ``bench/*.py`` flag is looked up in that script's ``--help``.
A synopsis that drifts from the parser fails both ways: a flag or choice the parser lacks, and a flag
or choice of the parser that no synopsis shows.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

from api.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "deploy" / "README.md"]
LINKED = [*DOCS, *sorted((ROOT / "models").glob("*/README.md"))]
TOP_DIRS = ("api", "bench", "data", "deploy", "docs", "models", "scripts", "services", "tests", "workers")
# arguments that name something a command writes, not something that must exist
OUTPUT_FLAGS = {"--out", "--dir", "--figure"}
PLACEHOLDER = re.compile(r"^(\.\.\.|<[^>]*>|[A-Z][A-Z0-9_]*(?:[,=:][A-Z0-9_]+)*(?::\d+)?)$")


@dataclass(frozen=True)
class Command:
    doc: Path
    line: int
    text: str

    def where(self) -> str:
        return f"{self.doc.relative_to(ROOT)}:{self.line}: {self.text}"


def _split(text: str) -> tuple[list[tuple[int, list[str]]], str]:
    """The fenced or indented code blocks ((first line number, lines), indentation kept) and the
    prose: the text with the blocks' lines blanked (for inline code spans and links)."""
    blocks: list[tuple[int, list[str]]] = []
    lines = text.split("\n")
    prose = list(lines)
    i = 0
    prev_blank = True
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith("```"):
            first = i
            i += 1
            while i < len(lines) and not lines[i].lstrip().startswith("```"):
                i += 1
            blocks.append((first + 2, lines[first + 1 : i]))
            prose[first : i + 1] = [""] * (min(i + 1, len(lines)) - first)
            i += 1
            prev_blank = False
            continue
        # an indented block starts after a blank line (also inside a list item); list items are not one
        if prev_blank and re.match(r"( {4,}|\t)\S", line) and not re.match(r"\s*([-*]|\d+\.) ", line):
            first = i
            while i < len(lines) and (lines[i].startswith("    ") or not lines[i].strip()):
                i += 1
            blocks.append((first + 1, lines[first:i]))
            prose[first:i] = [""] * (i - first)
            prev_blank = True
            continue
        prev_blank = not line.strip()
        i += 1
    return blocks, "\n".join(prose)


def _code_blocks(text: str) -> list[tuple[int, list[str]]]:
    return _split(text)[0]


def _prose(text: str) -> str:
    return _split(text)[1]


def _commands(block_start: int, body: list[str]) -> list[tuple[int, str]]:
    """Commands of a code block: a line ending in a backslash continues, so does a deeper-indented one."""
    out: list[tuple[int, str]] = []
    indent = None
    for offset, raw in enumerate(body):
        if not raw.strip():
            indent = None
            continue
        depth = len(raw) - len(raw.lstrip())
        if out and indent is not None and (out[-1][1].endswith("\\") or depth > indent):
            n, text = out[-1]
            out[-1] = (n, text.removesuffix("\\").rstrip() + " " + raw.strip())
            continue
        out.append((block_start + offset, raw.strip()))
        indent = depth
    return [(n, text.removesuffix("\\").rstrip()) for n, text in out]


@cache
def _doc_commands() -> tuple[Command, ...]:
    found = []
    for doc in DOCS:
        for start, body in _code_blocks(doc.read_text()):
            for n, text in _commands(start, body):
                found.append(Command(doc, n, text))
    return tuple(found)


def _paampc_args(text: str) -> list[str] | None:
    """The arguments after `paampc` (also `.venv/bin/paampc`, after environment assignments)."""
    try:
        words = shlex.split(text, comments=True)
    except ValueError:
        return None
    while words and re.match(r"^[A-Z_][A-Z0-9_]*=", words[0]):
        words = words[1:]
    if not words or Path(words[0]).name != "paampc":
        return None
    return words[1:]


def _paampc_commands() -> list[tuple[Command, list[str]]]:
    return [(c, args) for c in _doc_commands() if (args := _paampc_args(c.text)) is not None]


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _leaf(parser: argparse.ArgumentParser, args: list[str]) -> tuple[tuple[str, ...], argparse.ArgumentParser]:
    """The (sub)command path the arguments name and its parser: ('token', 'create') → that parser."""
    path: list[str] = []
    while (subs := _subparsers(parser)) and args and args[0] in subs:
        path.append(args[0])
        parser = subs[args[0]]
        args = args[1:]
    return tuple(path), parser


def _options(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    return {s: a for a in parser._actions for s in a.option_strings if s.startswith("--") and s != "--help"}


def _all_options(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings if s.startswith("--")}


def _dummy(action: argparse.Action | None) -> str:
    """A value the action's type accepts, for a placeholder such as DIR, N or <id>."""
    if action is None:
        return "dummy"
    if action.choices:
        return str(next(iter(action.choices)))
    convert = action.type or str
    for candidate in ("1", "0.5", "1,1", "M=1", "dummy"):
        try:
            convert(candidate)
        except (argparse.ArgumentTypeError, TypeError, ValueError):
            continue
        return candidate
    raise AssertionError(f"no dummy value for {action.option_strings}")


def _variants(args: list[str], parser: argparse.ArgumentParser) -> list[tuple[list[str], list[tuple[str, list[str]]]]]:
    """Concrete argument lists for a synopsis, one per alternative of `[--x | --y]`, with the
    `a|b` value lists seen on the way (checked against the parser's choices)."""
    path, leaf = _leaf(parser, args)
    opts = _options(leaf)
    rest = [w for w in args[len(path) :] for w in _unbracket(w)]
    # tokens → items: (flag, value or None) or a positional; "|" separates alternatives
    items: list[tuple[str, str | None] | str] = []
    i = 0
    while i < len(rest):
        word = rest[i]
        if word.startswith("--"):
            flag, eq, value = word.partition("=")
            action = opts.get(flag)
            takes_value = action is not None and action.nargs != 0
            if eq:
                items.append((f"{flag}={value}", None))  # kept as one word: the value may start with "-"
            elif takes_value and i + 1 < len(rest) and rest[i + 1] != "|":
                items.append((flag, rest[i + 1]))
                i += 1
            else:
                items.append((flag, None))
        elif word == "|" or word != "...":
            items.append(word)
        i += 1
    slots: list[list] = []  # each slot: one item, or the alternatives of an `a | b`
    pending = False
    for item in items:
        if item == "|":
            pending = True
        elif pending and slots:
            slots[-1].append(item)
            pending = False
        else:
            slots.append([item])
    variants = []
    for k in range(max((len(s) for s in slots), default=1)):
        argv, lists = list(path), []
        for slot in slots:
            item = slot[min(k, len(slot) - 1)]
            if isinstance(item, str):
                argv.append(_dummy(None) if PLACEHOLDER.match(item) else item)
                continue
            flag, value = item
            argv.append(flag)
            if value is None:
                continue
            action = opts.get(flag)
            if "|" in value and action is not None and action.choices:
                lists.append((flag, value.split("|")))
                value = value.split("|")[0]
            argv.append(_dummy(action) if PLACEHOLDER.match(value) else value)
        variants.append((argv, lists))
    return variants


def _unbracket(word: str) -> list[str]:
    word = word.strip("[]")
    return [word] if word else []


@cache
def _parser() -> argparse.ArgumentParser:
    return build_parser()


def _parse(argv: list[str]) -> str | None:
    """None when the CLI's parser accepts argv, else its error message."""
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            _parser().parse_args(argv)
    except SystemExit as exc:
        return err.getvalue().strip() or f"exit {exc.code}"
    return None


def test_every_paampc_command_in_the_docs_parses() -> None:
    commands = _paampc_commands()
    assert len(commands) >= 30, [c.where() for c, _ in commands]
    parser = _parser()
    parsed = 0
    for command, args in commands:
        for argv, value_lists in _variants(args, parser):
            error = _parse(argv)
            assert error is None, f"{command.where()}\n  as {argv}\n  {error}"
            parsed += 1
            _, leaf = _leaf(parser, argv)
            for flag, values in value_lists:
                choices = [str(c) for c in _options(leaf)[flag].choices]
                assert sorted(values) == sorted(choices), f"{command.where()}: {flag} lists {values}, CLI has {choices}"
    assert parsed >= len(commands)


def test_every_subcommand_and_flag_of_the_cli_has_a_synopsis() -> None:
    """A flag (or subcommand) the CLI has and no document shows is drift too."""
    parser = _parser()
    shown: dict[tuple[str, ...], set[str]] = {}
    for _, args in _paampc_commands():
        path, leaf = _leaf(parser, args)
        words = {w.partition("=")[0] for a in args for w in _unbracket(a)}
        shown.setdefault(path, set()).update(w for w in words if w in _options(leaf))
    leaves: list[tuple[tuple[str, ...], argparse.ArgumentParser]] = []

    def walk(p: argparse.ArgumentParser, path: tuple[str, ...]) -> None:
        subs = _subparsers(p)
        if not subs:
            leaves.append((path, p))
        for name, sub in subs.items():
            walk(sub, (*path, name))

    walk(parser, ())
    assert len(leaves) >= 10, leaves
    for path, leaf in leaves:
        assert path in shown, f"`paampc {' '.join(path)}` is in no code block of the docs"
        # an action is shown when one of its spellings is (--instances for --validation-instances,
        # --linear-skip for --no-linear-skip too)
        missing = sorted(
            a.option_strings[-1]
            for a in {id(a): a for a in _options(leaf).values()}.values()
            if not set(a.option_strings) & shown[path]
        )
        assert not missing, f"`paampc {' '.join(path)}`: no synopsis shows {missing}"


def test_inline_paampc_commands_use_real_flags() -> None:
    parser = _parser()
    checked = 0
    for doc in DOCS:
        for span in re.findall(r"`([^`]+)`", _prose(doc.read_text())):
            args = _paampc_args(" ".join(span.split()))
            if not args or args[0].startswith("-"):
                continue
            path, leaf = _leaf(parser, args)
            assert path, f"{doc.name}: `{span}` names no paampc subcommand"
            opts = _all_options(leaf)
            for word in args[len(path) :]:
                flag = word.strip("[]").partition("=")[0]
                if flag.startswith("--"):
                    assert flag in opts, f"{doc.name}: `{span}`: paampc {' '.join(path)} has no {flag}"
                    checked += 1
    assert checked >= 5


def _code_words(doc: Path) -> list[list[str]]:
    """Word lists of every inline code span and every code-block command of a document."""
    text = doc.read_text()
    spans = [" ".join(s.split()) for s in re.findall(r"`([^`]+)`", _prose(text))]
    lines = [c.text for c in _doc_commands() if c.doc == doc]
    return [re.split(r"[\s\"'()\[\],;]+", s) for s in spans + lines]


def test_every_path_the_docs_name_exists() -> None:
    checked = []
    for doc in DOCS:
        # what a command of the document writes may be read by the next one
        written = {
            w for words in _code_words(doc) for b, w in zip(["", *words], words, strict=False) if b in OUTPUT_FLAGS
        }
        for words in _code_words(doc):
            for before, word in zip(["", *words], words, strict=False):
                if before in OUTPUT_FLAGS or word in written or "<" in word or not word.startswith(TOP_DIRS):
                    continue
                word = word.rstrip(".:")
                if "/" not in word or not re.fullmatch(r"[\w./*-]+", word):
                    continue
                found = list(ROOT.glob(word)) if "*" in word else [ROOT / word]
                assert found and all(p.exists() for p in found), f"{doc.relative_to(ROOT)}: `{word}` does not exist"
                checked.append(word)
    for script in ("scripts/quickstart.sh", "scripts/test.sh"):
        assert f"bash {script}" in (ROOT / "README.md").read_text()
    assert len(checked) >= 40, checked
    assert {"scripts/quickstart.sh", "scripts/test.sh", "bench/simulation_study.py"} <= set(checked)


def _anchors(doc: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    anchors = set()
    for heading in re.findall(r"^#{1,6} (.+)$", doc.read_text(), flags=re.M):
        anchors.add(re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-"))
    return anchors


def test_every_relative_link_resolves() -> None:
    checked = 0
    for doc in LINKED:
        for target in re.findall(r"\]\(([^)\s]+)\)", _prose(doc.read_text())):
            if re.match(r"^[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            resolved = (doc.parent / path).resolve() if path else doc
            assert resolved.exists(), f"{doc.relative_to(ROOT)}: link {target} points at nothing"
            if anchor:
                assert resolved.suffix == ".md", target
                assert anchor in _anchors(resolved), (
                    f"{doc.relative_to(ROOT)}: no heading #{anchor} in {path or doc.name}"
                )
            checked += 1
    assert checked >= 40
    readme = (ROOT / "README.md").read_text()
    for page in (ROOT / "docs").glob("*.md"):
        assert f"](docs/{page.name}" in readme, f"README.md does not link docs/{page.name}"
    assert "](deploy/README.md" in readme


def _bench_invocations() -> dict[str, set[str]]:
    """bench/X.py → the flags the docs pass it."""
    used: dict[str, set[str]] = {}
    for doc in DOCS:
        for words in _code_words(doc):
            for i, word in enumerate(words):
                if not re.fullmatch(r"bench/\w+\.py", word):
                    continue
                flags = used.setdefault(word, set())
                for later in words[i + 1 :]:
                    if re.fullmatch(r"bench/\w+\.py", later) or later in {"&&", ";", "|"}:
                        break
                    if later.startswith("--"):
                        flags.add(later.partition("=")[0])
    return used


# one interpreter runs every script's --help (`python bench/X.py --help`, the imports shared):
# seconds instead of a fresh torch/Ray import per script
_HELP_ALL = """
import contextlib, io, json, runpy, sys
out = {}
for script in sys.argv[1:]:
    buf = io.StringIO()
    sys.argv = [script, "--help"]
    try:
        with contextlib.redirect_stdout(buf):
            runpy.run_path(script, run_name="__main__")
        out[script] = "FAILED: --help did not exit"
    except SystemExit as exc:
        out[script] = buf.getvalue() if exc.code in (0, None) else f"FAILED: exit {exc.code}"
    except Exception as exc:
        out[script] = f"FAILED: {exc!r}"
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def bench_help() -> dict[str, str]:
    scripts = sorted(s for s, flags in _bench_invocations().items() if flags)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", _HELP_ALL, *scripts], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_bench_invocations_use_flags_the_scripts_accept(bench_help: dict[str, str]) -> None:
    used = _bench_invocations()
    assert len(used) >= 8, used
    checked = 0
    for script, flags in used.items():
        assert (ROOT / script).is_file(), script
        if flags:
            assert not bench_help[script].startswith("FAILED"), bench_help[script]
        for flag in sorted(flags):
            assert re.search(rf"(?<![\w-]){re.escape(flag)}(?![\w-])", bench_help[script]), (
                f"{script} --help does not offer {flag}"
            )
            checked += 1
    assert checked >= 20, used
