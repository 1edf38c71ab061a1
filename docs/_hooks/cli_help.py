"""MkDocs hook for ``docs/cli.md``: insert the live ``--help`` text and check flag coverage.

* The marker ``<!-- cli-help -->`` is replaced by the output of ``torchrl-pcm --help`` and of
  ``torchrl-pcm COMMAND --help`` for every subcommand of :func:`torchrl_pcm.cli.build_parser`
  (the policy-spec epilog is shown once, not after every command).
* The hand-written part of the page must have a section ``## `torchrl-pcm COMMAND` `` for every
  subcommand, naming each of its flags in backticks, and must name every global flag; a flag
  table row (``| `--flag` |``) for a flag the parser does not have is an error too. Every
  problem is logged as a warning, so ``mkdocs build --strict`` fails on a stale page.

``tests/test_docs.py`` imports this file and runs :func:`coverage_problems` directly.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
from pathlib import Path

log = logging.getLogger("mkdocs.hooks.cli_help")

PAGE = "cli.md"
MARKER = "<!-- cli-help -->"
PROG = "torchrl-pcm"


def _parser() -> argparse.ArgumentParser:
    from torchrl_pcm.cli import build_parser

    return build_parser()


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _flags(parser: argparse.ArgumentParser) -> list[str]:
    """Long option strings (or the short one when there is no long one), without ``--help``."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction) or not action.option_strings:
            continue
        longs = [s for s in action.option_strings if s.startswith("--")]
        out.append(longs[0] if longs else action.option_strings[0])
    return out


def parser_surface(parser: argparse.ArgumentParser | None = None) -> tuple[list[str], dict[str, list[str]]]:
    """``(global flags, {subcommand: flags})`` of the ``torchrl-pcm`` parser."""
    parser = parser or _parser()
    return _flags(parser), {name: _flags(sub) for name, sub in _subcommands(parser).items()}


def _sections(markdown: str) -> dict[str, str]:
    """``{subcommand: section text}`` for headings ``## `torchrl-pcm NAME` ``."""
    heading = re.compile(r"^##\s+`" + re.escape(PROG) + r"\s+([\w-]+)`\s*$", re.M)
    out = {}
    for m in heading.finditer(markdown):
        end = len(markdown)
        nxt = re.compile(r"^##\s", re.M).search(markdown, m.end())
        if nxt:
            end = nxt.start()
        out[m.group(1)] = markdown[m.end():end]
    return out


def _mentions(text: str, flag: str) -> bool:
    return re.search(r"`" + re.escape(flag) + r"(?![\w-])", text) is not None


def coverage_problems(markdown: str, parser: argparse.ArgumentParser | None = None) -> list[str]:
    """Everything the hand-written CLI page misses or gets wrong, as messages (empty: fine)."""
    markdown = markdown.replace(MARKER, "")
    global_flags, commands = parser_surface(parser)
    sections = _sections(markdown)
    problems = []
    for flag in global_flags:
        if not _mentions(markdown, flag):
            problems.append(f"global flag {flag} is not documented")
    for name, flags in commands.items():
        if name not in sections:
            problems.append(f"subcommand {name!r} has no section '## `{PROG} {name}`'")
            continue
        for flag in flags:
            if not _mentions(sections[name], flag):
                problems.append(f"flag {flag} of '{PROG} {name}' is not documented in its section")
    for name, text in sections.items():
        if name not in commands:
            problems.append(f"section '{PROG} {name}' documents a subcommand the parser does not have")
            continue
        for row_flag in re.findall(r"^\|\s*`(--?[\w-]+)", text, re.M):
            if row_flag not in commands[name] and row_flag not in global_flags:
                problems.append(f"'{PROG} {name}' table lists {row_flag}, which the parser does not have")
    return problems


def help_markdown(parser: argparse.ArgumentParser | None = None, width: int = 100) -> str:
    """The ``--help`` text of the program and of every subcommand, as markdown code blocks."""
    parser = parser or _parser()
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(width)
    try:
        epilog = parser.epilog
        parser.epilog = None
        parts = [f"### `{PROG} --help`\n\n```text\n{parser.format_help().rstrip()}\n```\n"]
        parser.epilog = epilog
        for name, sub in _subcommands(parser).items():
            sub_epilog = sub.epilog
            sub.epilog = None
            try:
                text = sub.format_help().rstrip()
            finally:
                sub.epilog = sub_epilog
            parts.append(f"### `{PROG} {name} --help`\n\n```text\n{text}\n```\n")
        if epilog:
            parts.append(f"### Policy specs (printed after every `--help`)\n\n```text\n{epilog.rstrip()}\n```\n")
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(parts)


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri != PAGE:
        return markdown
    for problem in coverage_problems(markdown):
        log.warning("docs/%s: %s", PAGE, problem)
    if MARKER not in markdown:
        log.warning("docs/%s: marker %s not found; the --help text was not inserted", PAGE, MARKER)
        return markdown
    return markdown.replace(MARKER, help_markdown())


if __name__ == "__main__":  # print the generated help markdown
    print(help_markdown())
    for p in coverage_problems((Path(__file__).resolve().parents[1] / PAGE).read_text()):
        print("PROBLEM:", p)
