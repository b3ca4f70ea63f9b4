"""What people read: README.md and docs/*.md.

(a) Every relative link resolves: its file or folder exists and, for a ``#anchor``, the target
    page has a heading of that slug (GitHub's rules: lowercase, spaces to hyphens, punctuation
    dropped, ``-1``, ``-2`` ... for repeats).
(b) Every ``python ...`` command they show parses with the parser of the command it runs
    (``sweeps.cli.parser``, the ``python -m preforl`` parser, the ``tracking.*`` modules'
    ``parser()``): its flags exist, and values are checked where they are real (a suite's name,
    an ablation); placeholders such as ``NAME``, ``N`` or ``DIR`` stand for any value, and
    shell variables are values like any other. Read: every line of a ``bash`` block (backslash
    continuations joined, ``&&``/``;``/``|`` chains split, a ``python`` command quoted inside
    another, ``docker compose run ... sweep ARGS`` as ``sweeps/run.py ARGS``); a ``text``
    block's lines that start with ``python`` (usage synopses, ``[--x N]`` read as given); and
    inline code spans that start with ``python`` and give an option. A ``...`` token is an
    elision and is dropped, the rest still checked. Benchmark scripts build their parsers
    inside ``main()``, so their flags are checked against the script's source. A ``toml``
    block is a campaign file and must load as one, each sweep's options parsing as
    ``sweeps/run.py``'s. Every code block must name its language, so none goes unread.

    A block whose first line is ``# file: PATH`` is a tutorial's file (docs/extending.md):
    not a campaign file, and ``python PATH`` runs the page's own script, whose flags are not
    this project's. tests/test_extending.py writes those files and runs the page's commands.

    Not checked, by nature: ``python -m pytest ...`` and ``python -m pip ...`` (their own
    command lines, not this project's), and an inline span with no option (``python -m
    preforl`` names a command).

No subprocess: the parsers are imported and called, so this runs in seconds.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib
import inspect
import io
import re
import shlex
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SHELL_BLOCKS = {"bash", "sh", "shell", "console"}
PLACEHOLDER = re.compile(r"[A-Z][A-Z0-9_]*")  # NAME, N, DIR, URI, HOST, BUCKET ...
SEPARATORS = {"&&", "||", ";", "|"}

_FENCE = re.compile(r"^ {0,3}(`{3,}|~{3,})\s*([\w+-]*)")
_HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
_CODE_SPAN = re.compile(r"(`+)(.+?)\1")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:|^//")


@dataclass(frozen=True)
class Block:
    page: Path
    line: int  # 1-based line of the block's first content line
    lang: str
    text: str


def _split(page: Path) -> tuple[list[tuple[int, str]], list[Block]]:
    """A page's prose lines (numbered) and its fenced code blocks."""
    prose: list[tuple[int, str]] = []
    blocks: list[Block] = []
    fence: str | None = None
    lang, start = "", 0
    body: list[str] = []
    for number, line in enumerate(page.read_text().splitlines(), 1):
        match = _FENCE.match(line)
        if fence is None:
            if match:
                fence, lang, start, body = match.group(1), match.group(2).lower(), number + 1, []
            else:
                prose.append((number, line))
        elif match and match.group(1).startswith(fence) and not match.group(2):
            blocks.append(Block(page, start, lang, "\n".join(body)))
            fence = None
        else:
            body.append(line)
    assert fence is None, f"{page.name}: a code block opened at line {start - 1} never closes"
    return prose, blocks


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: its rendered text lowercased, punctuation dropped, spaces
    to hyphens."""
    text = _CODE_SPAN.sub(lambda m: m.group(2), heading)
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", text)  # a link keeps its text
    text = re.sub(r"<[^>]+>", "", text).replace("*", "")
    text = re.sub(r"[^\w\- ]", "", text.lower())
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    seen: dict[str, int] = {}
    found = set()
    for _, line in _split(page)[0]:
        match = _HEADING.match(line)
        if match:
            base = slug(match.group(2))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return found


def _links(page: Path) -> Iterator[tuple[int, str]]:
    for number, line in _split(page)[0]:
        for match in _LINK.finditer(_CODE_SPAN.sub("", line)):
            yield number, match.group(1)


def test_slug_follows_githubs_rules() -> None:
    assert slug("Seeds where a verdict is open: `--until-decided`") == \
        "seeds-where-a-verdict-is-open---until-decided"
    assert slug("Searches: random, Optuna's TPE, ASHA") == "searches-random-optunas-tpe-asha"
    assert slug("Datasets per seed: `dataset_seed`") == "datasets-per-seed-dataset_seed"
    assert slug("`--dry-run`'s estimate against a real sweep (2026-12-15)") == \
        "--dry-runs-estimate-against-a-real-sweep-2026-12-15"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page: Path) -> None:
    broken = []
    for number, target in _links(page):
        if _SCHEME.match(target):
            continue  # a web address or mailto: not this repository's
        path, _, anchor = target.partition("#")
        resolved = (page.parent / path).resolve() if path else page
        if not resolved.exists():
            broken.append(f"line {number}: {target}: no {resolved.relative_to(ROOT)}")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"line {number}: {target}: no heading #{anchor} in "
                          f"{resolved.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}:\n" + "\n".join(broken)


# (b) commands ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Command:
    block: Block
    line: int
    tokens: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.block.page.relative_to(ROOT)}:{self.line}: {shlex.join(self.tokens)}"


def _logical_lines(block: Block) -> Iterator[tuple[int, str]]:
    """The block's lines with ``\\`` continuations joined, each with its first line's number."""
    pending, first = "", 0
    for offset, line in enumerate(block.text.splitlines()):
        if not pending:
            first = block.line + offset
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        yield first, pending + line
        pending = ""
    if pending:
        yield first, pending


def _segments(text: str) -> Iterator[list[str]]:
    """The simple commands of a shell line: split at ``&&``, ``||``, ``;`` and ``|``, leading
    ``VAR=value`` assignments and ``do``/``then``/``time`` dropped; a ``...`` token (an elided
    part of a command, as in ``python sweeps/run.py ... --resume``) is dropped too, so the
    flags shown are still checked."""
    tokens = shlex.split(text, comments=True)
    current: list[str] = []
    for token in [*tokens, ";"]:
        if token in SEPARATORS:
            while current and (current[0] in {"do", "then", "else", "time"}
                               or re.fullmatch(r"[A-Za-z_]\w*=\S*", current[0])):
                current.pop(0)
            if current:
                yield current
            current = []
        elif token != "...":
            current.append(token)


def _python_commands(block: Block, number: int, text: str) -> Iterator[Command]:
    try:
        segments = list(_segments(text))
    except ValueError as error:  # an unclosed quote: test_command_parses reports it
        yield Command(block, number, (f"not a shell line ({error})", text))
        return
    for tokens in segments:
        for token in tokens[1:]:  # a command inside a quoted one: ray exec ... "cd /app && python ..."
            if re.search(r"(^|\s)python3? ", token):
                yield from _python_commands(block, number, token)
        if tokens[0] in ("python", "python3"):
            yield Command(block, number, tuple(tokens))
        elif tokens[:2] == ["docker", "compose"] and "run" in tokens:
            # the compose file's sweep service runs sweeps/run.py with the arguments given
            rest = tokens[tokens.index("run") + 1:]
            while rest and rest[0].startswith("-"):
                rest.pop(0)
            if rest[:1] == ["sweep"]:
                yield Command(block, number, ("python", "sweeps/run.py", *rest[1:]))


def _synopses(block: Block) -> Iterator[tuple[int, str]]:
    """A ``text`` block's usage synopses (architecture.md's "Command lines"): a line that starts
    with ``python `` and the indented lines under it, read as the command with every optional
    part given (``[--seed N]`` as ``--seed N``; ``[--experiment ...]``, a repeat, left out) and
    the first of each ``a|b|c``."""
    current: tuple[int, list[str]] | None = None
    for offset, line in enumerate([*block.text.splitlines(), ""]):
        if current and line[:1].isspace() and not line.lstrip().startswith("#"):
            current[1].append(line)
            continue
        if current:
            text = re.sub(r"\[--[\w-]+ \.\.\.\]", " ", " ".join(current[1]))  # [--x ...]: again
            text = re.sub(r"[\[\]]", " ", text)
            yield current[0], " ".join(token.split("|")[0] for token in text.split())
            current = None
        if line.startswith("python "):
            current = (block.line + offset, [line])


def _inline(page: Path) -> Iterator[tuple[Block, int, str]]:
    """The prose's inline commands: code spans that start with ``python`` and give an option
    (``python -m preforl`` alone names the command, it does not run it), read as synopses;
    a span may wrap over lines."""
    prose = _split(page)[0]
    text = "\n".join(line for _, line in prose)
    starts = [0]
    for _, line in prose:
        starts.append(starts[-1] + len(line) + 1)
    for match in re.finditer(r"(`+)(.+?)\1", text, re.DOTALL):
        span = " ".join(match.group(2).split())
        if re.match(r"python3? ", span) and " --" in span:
            index = max(i for i, start in enumerate(starts) if start <= match.start())
            number = prose[index][0]
            block = Block(page, number, "inline", span)
            yield from ((block, n, t) for n, t in _synopses(block))


def _blocks() -> list[Block]:
    return [block for page in PAGES for block in _split(page)[1]]


FILE_LINE = re.compile(r"^# file: (\S+)$")  # a tutorial's file (docs/extending.md), to write


def file_name(block: Block) -> str | None:
    """The path a block's first line names (``# file: PATH``): the block is that file's text,
    not a campaign file or a command (tests/test_extending.py writes it)."""
    match = FILE_LINE.match(block.text.partition("\n")[0])
    return match.group(1) if match else None


@functools.cache
def _page_files(page: Path) -> set[str]:
    return {name for block in _split(page)[1] if (name := file_name(block))}


def _commands() -> list[Command]:
    commands: list[Command] = []
    for block in _blocks():
        lines = (_logical_lines(block) if block.lang in SHELL_BLOCKS else
                 _synopses(block) if block.lang == "text" else iter(()))
        for number, text in lines:
            commands.extend(_python_commands(block, number, text))
    for page in PAGES:
        for block, number, text in _inline(page):
            commands.extend(_python_commands(block, number, text))
    return commands


COMMANDS = _commands()


class _Choices(list):  # type: ignore[type-arg]
    """An option's choices, and any placeholder."""

    def __contains__(self, value: object) -> bool:
        return (isinstance(value, str) and PLACEHOLDER.fullmatch(value) is not None) or \
            super().__contains__(value)


def _lenient(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The parser, with placeholders accepted as any option's value."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _lenient(sub)
            continue
        if callable(action.type):
            convert = action.type

            def lenient_type(text: str, convert: Callable[[str], object] = convert) -> object:
                return text if PLACEHOLDER.fullmatch(text) else convert(text)

            action.type = lenient_type
        if action.choices is not None:
            action.choices = _Choices(action.choices)
    return parser


def _preforl_parser() -> argparse.ArgumentParser:
    from preforl import __main__ as cli

    # _parser() takes the train epilog's algorithm help where the CLI documents --algo's own
    # hyperparameters; the flags do not depend on it
    required = [p for p in inspect.signature(cli._parser).parameters.values()
                if p.default is inspect.Parameter.empty]
    return cli._parser(*[""] * len(required))


def _parser_for(tokens: tuple[str, ...]) -> tuple[argparse.ArgumentParser | None, list[str]]:
    """The parser of a ``python`` command line and the arguments it gets; None for pytest's
    and pip's own command lines (not this project's)."""
    if re.fullmatch(r"(\$\{?\w+\}?/)?sweeps/run.py", tokens[1]):  # or $PREFORL/sweeps/run.py
        from sweeps.cli import parser

        return parser(), list(tokens[2:])
    if tokens[1] == "-m" and tokens[2] == "preforl":
        return _preforl_parser(), list(tokens[3:])
    if tokens[1] == "-m" and tokens[2].startswith("tracking."):
        return importlib.import_module(tokens[2]).parser(), list(tokens[3:])
    if tokens[1] == "-m" and tokens[2] in ("pytest", "pip"):
        return None, []  # their own command lines, not this project's
    raise AssertionError("a python command this test does not know how to check; add its "
                         "parser to tests/test_docs.py")


def test_every_code_block_names_its_language() -> None:
    """So that no command hides in a block this test does not read: bash (checked), text
    (output and synopses: a line starting with ``python`` is checked), toml (a campaign file,
    loaded), python and others (read by nobody here)."""
    unnamed = [f"{b.page.relative_to(ROOT)}:{b.line - 1}" for b in _blocks() if not b.lang]
    assert not unnamed, f"code blocks without a language: {', '.join(unnamed)}"


def test_the_docs_show_commands() -> None:
    shown = {" ".join(c.tokens[:3]) for c in COMMANDS}
    assert {"python sweeps/run.py --suite", "python -m preforl", "python -m tracking.report"} \
        <= shown, shown


@pytest.mark.parametrize("command", COMMANDS, ids=str)
def test_command_parses(command: Command) -> None:
    tokens = command.tokens
    assert tokens[0].startswith("python"), f"{command.block.page.name}:{command.line}: " \
        f"{tokens[0]}: {tokens[1]}"
    if tokens[1].startswith("benchmarks/"):
        script = ROOT / tokens[1]
        assert script.is_file(), f"{command}: no {tokens[1]}"
        source = script.read_text()
        unknown = [t.partition("=")[0] for t in tokens[2:] if t.startswith("--")
                   and f'"{t.partition("=")[0]}"' not in source]
        assert not unknown, f"{command}: {tokens[1]} has no option {', '.join(unknown)}"
        return
    if tokens[1] in _page_files(command.block.page):
        return  # the page's own script (its files are run by tests/test_extending.py)
    parser, args = _parser_for(tokens)
    if parser is None:
        return
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            _lenient(parser).parse_args(args)
        except SystemExit as exit_:
            asked_help = "-h" in args or "--help" in args
            assert asked_help and exit_.code == 0, f"{command}\n{err.getvalue()}"


@pytest.mark.parametrize("block", [b for b in _blocks() if b.lang == "toml" and not file_name(b)],
                         ids=lambda b: f"{b.page.relative_to(ROOT)}:{b.line}")
def test_campaign_file_loads(block: Block, tmp_path: Path) -> None:
    from sweeps.campaign import load_campaign
    from sweeps.cli import campaign_parser

    path = tmp_path / "example.toml"
    path.write_text(block.text)
    campaign = load_campaign(str(path))
    for sweep in campaign.sweeps:
        campaign_parser().parse_args([*sweep.argv, "--experiment", sweep.experiment])
