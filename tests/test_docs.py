"""The docs cannot rot: every relative link resolves, every ``odinseg`` command parses.

Checked on README.md, MODEL_CARD.md and docs/*.md:

- every relative link and image ``[text](target)`` names an existing file, and a ``#anchor``
  (in the same page or another) names a heading of that page (GitHub's slugs);
- every ``odinseg ...`` command, in ```bash blocks (also ``python -m odinseg`` and
  ``torchrun ... -m odinseg``) and in inline code, names an existing subcommand and only
  options that the subcommand's argparse parser accepts; ``section.key=value`` overrides of
  ``odinseg train`` name keys of the training config;
- the README stays at most 250 lines.
"""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", ROOT / "MODEL_CARD.md", *(ROOT / "docs").glob("*.md")])
README_MAX_LINES = 250

FENCE = re.compile(r"^(```|~~~)(.*)$")
LINK = re.compile(r"!?\[(?:[^\]\[]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML_SRC = re.compile(r"<(?:img|a)\b[^>]*?\b(?:src|href)=\"([^\"]+)\"", re.I)
INLINE_CODE = re.compile(r"(?<!`)`([^`]+)`(?!`)")
OVERRIDE = re.compile(r"^([a-z_][a-z0-9_]*(?:\.[a-z_][a-z0-9_]*)+)=")


def command_parser() -> argparse.ArgumentParser:
    """The ``odinseg`` parser, built by the CLI code itself (adapt here if the CLI moves)."""
    import odinseg.cli as cli

    for name in ("build_parser", "make_parser", "parser"):
        build = getattr(cli, name, None)
        if callable(build):
            return build()
    raise AssertionError("odinseg.cli: no build_parser(); update command_parser() in tests/test_docs.py")


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("odinseg parser has no subcommands")


# ---------------------------------------------------------------------- markdown


def split_page(text: str) -> tuple[list[tuple[str, list[str]]], str]:
    """(fenced blocks as (info string, lines), the prose with the blocks blanked out)."""
    blocks, prose, current, info = [], [], None, ""
    for line in text.splitlines():
        fence = FENCE.match(line.strip())
        if current is None and fence:
            current, info = [], fence.group(2).strip().lower()
            prose.append("")
        elif current is not None and line.strip().startswith(("```", "~~~")):
            blocks.append((info, current))
            current = None
            prose.append("")
        elif current is not None:
            current.append(line)
        else:
            prose.append(line)
    assert current is None, "unclosed code fence"
    return blocks, "\n".join(prose)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"`|\*\*|__", "", heading.strip()).lower()
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    _, prose = split_page(path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set()
    for line in prose.splitlines():
        match = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if match:
            base = slug(match.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[str]:
    _, prose = split_page(path.read_text(encoding="utf-8"))
    prose = INLINE_CODE.sub("", prose)
    return LINK.findall(prose) + HTML_SRC.findall(prose)


def link_problems(path: Path) -> list[str]:
    problems = []
    for target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path
        name = f"{path.relative_to(ROOT)}: link {target!r}"
        if not resolved.exists():
            problems.append(f"{name}: no such file")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            problems.append(f"{name}: no heading with anchor #{anchor} in {resolved.relative_to(ROOT)}")
    return problems


# ---------------------------------------------------------------------- commands


def bash_commands(lines: list[str]) -> list[str]:
    """The odinseg command lines of one bash block (continuations joined, comments cut)."""
    joined, buffer = [], ""
    for line in lines:
        buffer += line.rstrip()
        if buffer.endswith("\\"):
            buffer = buffer[:-1] + " "
            continue
        joined.append(buffer)
        buffer = ""
    if buffer:
        joined.append(buffer)
    commands = []
    for line in joined:
        for part in re.split(r"&&|\|\||;|\|", line):
            words = part.strip()
            match = re.search(r"(?:^|\s-m\s+|^python\s+-m\s+)odinseg\s+(.*)$", words)
            if match and (words.startswith(("odinseg ", "python", "torchrun")) or " -m odinseg " in f" {words} "):
                commands.append("odinseg " + match.group(1))
    return commands


def inline_commands(prose: str) -> list[str]:
    return [" ".join(code.split()) for code in INLINE_CODE.findall(prose)
            if re.match(r"^(odinseg|python -m odinseg|torchrun .*-m odinseg) [a-z]", " ".join(code.split()))]


def page_commands(path: Path) -> list[str]:
    blocks, prose = split_page(path.read_text(encoding="utf-8"))
    commands = []
    for info, lines in blocks:
        if info in ("bash", "sh", "shell", "console"):
            commands += bash_commands(lines)
    for command in inline_commands(prose):
        command = re.sub(r"^(python -m |torchrun .*?-m )", "", command)
        commands.append(command)
    return commands


def words_of(command: str) -> list[str]:
    try:
        words = shlex.split(command, comments=True)
    except ValueError:  # an unbalanced quote in a prose example
        words = command.split()
    return [w.strip("[]()") for w in words if w.strip("[]()")]


def training_keys() -> set[str] | None:
    import dataclasses

    from odinseg.train.experiment import ExperimentConfig

    def walk(value, prefix=""):
        keys = set()
        for field in dataclasses.fields(value):
            child = getattr(value, field.name)
            keys.add(prefix + field.name)
            if dataclasses.is_dataclass(child):
                keys |= walk(child, prefix + field.name + ".")
        return keys

    return walk(ExperimentConfig())


def command_problems(command: str, parsers: dict[str, argparse.ArgumentParser], keys: set[str]) -> list[str]:
    words = words_of(command)[1:]
    if not words:
        return []
    name, rest = words[0], words[1:]
    if name not in parsers:
        return [f"{command!r}: no subcommand {name!r} (have {', '.join(sorted(parsers))})"]
    parser = parsers[name]
    problems = []
    for word in rest:
        if word.startswith("--") and len(word) > 2:
            option = word.split("=", 1)[0]
            if option not in parser._option_string_actions:
                problems.append(f"{command!r}: odinseg {name} has no option {option}")
        elif name == "train" and (match := OVERRIDE.match(word)):
            key = match.group(1)
            top = key.split(".", 1)[0]
            if top != "model" and key not in keys:  # model.* overrides the preset's own fields
                problems.append(f"{command!r}: no training config key {key}")
    return problems


# ---------------------------------------------------------------------- tests


def test_pages_found():
    assert (ROOT / "README.md") in PAGES and (ROOT / "docs" / "design.md") in PAGES


def test_readme_is_short():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").count("\n")
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines (at most {README_MAX_LINES}): move detail to docs/"


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(path):
    assert not link_problems(path), "\n".join(link_problems(path))


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_commands_parse(path):
    parsers = subparsers(command_parser())
    keys = training_keys()
    commands = page_commands(path)
    problems = [p for command in commands for p in command_problems(command, parsers, keys)]
    assert not problems, "\n".join(problems)


def test_every_page_is_indexed_in_the_readme():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    missing = [p.name for p in (ROOT / "docs").glob("*.md") if f"(docs/{p.name})" not in readme]
    assert not missing, f"README.md does not link {missing}"


def test_the_checker_catches_mistakes(tmp_path):
    """The checks above can fail: a broken link, a missing anchor, a wrong option, a wrong command."""
    parsers = subparsers(command_parser())
    keys = training_keys()
    assert command_problems("odinseg segment x --out y --no-such-option 3", parsers, keys)
    assert command_problems("odinseg segmnt x --out y", parsers, keys)
    assert command_problems("odinseg train --config c --out r train.no_such_key=1", parsers, keys)
    assert not command_problems("odinseg segment x --out y --views-per-pass 0", parsers, keys)
    page = tmp_path / "page.md"
    page.write_text("# Title\n\n## A section\n\n[ok](#a-section) [bad](#nope) [gone](missing.md)\n"
                    "![img](page.md)\n\n```bash\nodinseg eval --task instance --pred P --gt G --bogus\n```\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        problems = link_problems(page)
    finally:
        ROOT = saved
    assert len(problems) == 2 and "#nope" in problems[0] and "missing.md" in problems[1], problems
    assert page_commands(page) == ["odinseg eval --task instance --pred P --gt G --bogus"]


def test_code_cites_existing_doc_sections():
    """Docstrings cite ``docs/<page>.md#<anchor>``: the page and its heading must exist."""
    cite = re.compile(r"\b(docs/[\w.-]+\.md)(?:#([\w-]+))?")
    problems = []
    for path in sorted((ROOT / "odinseg").rglob("*.py")):
        for page, anchor in cite.findall(path.read_text(encoding="utf-8")):
            target = ROOT / page
            if not target.is_file():
                problems.append(f"{path.relative_to(ROOT)}: cites {page}, which does not exist")
            elif anchor and anchor not in anchors(target):
                problems.append(f"{path.relative_to(ROOT)}: cites {page}#{anchor}, no such heading")
    assert not problems, "\n".join(problems)
