"""Issue 11: every `fiedler ...` command line quoted in README.md and docs/*.md parses with the
real CLI parser (the typer app's click commands, `make_context`, nothing invoked).

Quoted lines come from shell code blocks (with `\\` continuations), from the `### `fiedler
...`` section headings (synopses: `[--opt VALUE]`, `a|b|c` alternatives, UPPERCASE
placeholders) and from inline code spans. An unknown command or option, a value outside an
option's choices, or a synopsis alternative the parser refuses fails the test. Inline spans may
leave out required arguments (prose such as "`fiedler mocap --source vicon-udp`"); code blocks
and headings may not.
"""

from __future__ import annotations

import contextlib
import re
import shlex
from pathlib import Path

import pytest
import typer
from fiedler.agent.cli.main import app
from typer._click.exceptions import MissingParameter, UsageError
from typer.core import TyperGroup as Group
from typer.exceptions import Exit

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
ROOT = typer.main.get_command(app)
PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_.:]*$")  # CONFIG, FILE.mcap is not: handled below


def quoted_commands(path: Path) -> list[tuple[str, str, bool]]:
    """(where, command line, complete) for every fiedler command quoted in a markdown file."""
    out: list[tuple[str, str, bool]] = []
    text = path.read_text(encoding="utf-8")
    in_block, lang, pending = False, "", ""
    for n, line in enumerate(text.splitlines(), 1):
        where = f"{path.name}:{n}"
        if line.startswith("```"):
            in_block, lang = (not in_block), line[3:].strip()
            continue
        if in_block:
            if lang not in ("bash", "sh", "shell", "console", ""):
                continue
            line = pending + line.strip()
            if not pending:
                line = re.sub(r"\s+#.*$", "", line)  # a shell comment
            if line.endswith("\\"):
                pending = line[:-1] + " "
                continue
            pending = ""
            for part in re.split(r"&&|;|\|(?!\w)", line):
                toks = part.strip().removeprefix("$ ").split(None, 1)
                if toks and (toks[0] == "fiedler" or toks[0].endswith("/fiedler")):
                    out.append((where, "fiedler " + (toks[1] if len(toks) > 1 else ""), True))
            continue
        m = re.match(r"^#+ `(fiedler [^`]*)`", line)
        if m:  # a synopsis when it names an argument or option, else a title
            complete = bool(re.search(r" -|[A-Z]{2}", m.group(1)))
            out.append((where + " (heading)", m.group(1), complete))
            continue
        for span in re.findall(r"`(fiedler [^`<]+)`", line):
            out.append((where, re.split(r"\s[>|]\s", span)[0], False))  # no redirection
    return out


def expand(synopsis: str) -> list[list[str]]:
    """A synopsis as concrete argument lists: brackets dropped, `[...]` dropped, each `a|b`
    alternative tried once, placeholders replaced by a value every parser type accepts."""
    text = synopsis.replace("[...]", " ").replace("...", " ")
    text = re.sub(r"[\[\]]", " ", text)
    toks = shlex.split(text)[1:]  # drop "fiedler"
    alts = [i for i, t in enumerate(toks) if "|" in t and not t.startswith("<")]
    variants = [list(toks)]
    for i in alts:
        for choice in toks[i].split("|")[1:]:
            v = list(toks)
            v[i] = choice
            variants.append(v)
    result = []
    for v in variants:
        v = [t.split("|")[0] if "|" in t else t for t in v]
        v = ["1" if PLACEHOLDER.match(t) or re.match(r"^FILE\.\w+$", t) else t for t in v]
        result.append(v)
    return result


def parse(args: list[str]) -> None:
    """Descend the command tree and parse the rest with the leaf command's parser."""
    cmd, path = ROOT, ["fiedler"]
    while isinstance(cmd, Group) and args and not args[0].startswith("-"):
        sub = cmd.get_command(None, args[0])  # type: ignore[arg-type]
        if sub is None:
            raise UsageError(f"no such command {args[0]!r} under {' '.join(path)}")
        cmd, path, args = sub, [*path, args[0]], args[1:]
    with contextlib.suppress(Exit):  # --version / --help: parsed, and would have exited
        cmd.make_context(" ".join(path), list(args))


CASES = [c for p in DOCS for c in quoted_commands(p)]


def test_the_docs_quote_commands_at_all() -> None:
    readme = [c for c in CASES if c[0].startswith("README.md")]
    headings = [c for c in readme if "(heading)" in c[0]]
    assert len(readme) >= 20 and len(headings) >= 10, readme


@pytest.mark.parametrize("where, line, complete", CASES, ids=[f"{c[0]}" for c in CASES])
def test_quoted_command_parses(where: str, line: str, complete: bool) -> None:
    for args in expand(line):
        try:
            parse(args)
        except MissingParameter:
            if complete:
                raise AssertionError(f"{where}: `{line}` misses a required argument") from None
        except UsageError as err:
            raise AssertionError(f"{where}: `{line}` ({' '.join(args)}): "
                                 f"{err.format_message()}") from None


def test_the_checker_catches_a_wrong_line() -> None:
    """The parser check is not vacuous: the README's old mistakes are refused."""
    for bad in ("fiedler bridge CONFIG --id 1 --backend loopback|create|virtual-create",
                "fiedler mocap CONFIG --source replay FILE.csv",
                "fiedler vicon-emulator CONFIG --noise-mm 1",
                "fiedler run CONFIG --frobnicate"):
        with pytest.raises(UsageError):
            for args in expand(bad):
                parse(args)
