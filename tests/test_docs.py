"""The documentation: the site builds with warnings as errors, every Python example runs, and
the command-line page covers every subcommand and flag of ``torchrl_pcm.cli.build_parser()``.

Examples: every fenced block whose info string is ``python`` (or ``py``) in ``docs/**/*.md``
and ``README.md`` is executed; the blocks of one page run in order in one namespace, in a
temporary working directory. A block opts out with the visible info string
``{.python .no-run}`` (kept for the few examples that need files a reader has and the test
machine has not).
"""

from __future__ import annotations

import importlib.util
import logging
import re
import traceback
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs"

_FENCE = re.compile(r"^(?P<indent>[ \t]*)(?P<fence>`{3,}|~{3,})[ \t]*(?P<info>[^\n`]*)$")
_RUNNABLE = {"python", "py"}

# README.md's example trains a full-size model with the default budget (minutes on 2 cores).
# Until the README example is shrunk, the test runs it with these substitutions (each applied
# only where its text occurs); everything else in the block runs as written.
README_SUBSTITUTIONS: dict[str, str] = {}  # the README's example is already small


def code_blocks(text: str) -> list[tuple[int, str, str]]:
    """``(line number, info string, code)`` of every fenced code block in a markdown text."""
    lines = text.split("\n")
    out = []
    i = 0
    while i < len(lines):
        m = _FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        fence, indent, info = m.group("fence"), m.group("indent"), m.group("info").strip()
        body = []
        j = i + 1
        while j < len(lines):
            stripped = lines[j].strip()
            if stripped.startswith(fence[0] * len(fence)) and not stripped.strip(fence[0]):
                break
            body.append(lines[j][len(indent):] if lines[j].startswith(indent) else lines[j])
            j += 1
        out.append((i + 1, info, "\n".join(body)))
        i = j + 1
    return out


def runnable(info: str) -> bool:
    """True for ``python``/``py`` fences; ``{.python .no-run}`` and other languages are not run."""
    if info.startswith("{"):
        classes = re.findall(r"\.([\w-]+)", info)
        return bool(classes) and classes[0] in _RUNNABLE and "no-run" not in classes
    return info.split()[0] in _RUNNABLE if info else False


def example_pages() -> list[Path]:
    """Pages with at least one runnable block (``docs/**/*.md`` and ``README.md``)."""
    pages = sorted(DOCS.rglob("*.md")) + [REPO / "README.md"]
    return [p for p in pages if any(runnable(info) for _, info, _ in code_blocks(p.read_text()))]


def _page_id(path: Path) -> str:
    return str(path.relative_to(REPO))


# ---------------------------------------------------------------------------- extraction itself
def test_code_block_extraction_and_opt_out():
    text = "\n".join([
        "# t", "```python", "a = 1", "```", "text", "```{.python .no-run}", "b = 2", "```",
        "```bash", "ls", "```", "- item", "", "    ```python", "    c = 3", "    ```",
    ])
    blocks = code_blocks(text)
    assert [(n, info) for n, info, _ in blocks] == [
        (2, "python"), (6, "{.python .no-run}"), (9, "bash"), (14, "python")]
    assert [code for _, info, code in blocks if runnable(info)] == ["a = 1", "c = 3"]


def test_readme_has_a_python_example():
    assert REPO / "README.md" in example_pages(), "README.md lost its ```python example"


def test_every_page_has_examples_or_is_reference():
    """The user guide pages carry runnable examples (reference pages may not)."""
    reference = {"api.md", "benchmarks.md", "cli.md", "install.md"}
    missing = [
        _page_id(p) for p in sorted(DOCS.rglob("*.md"))
        if p.name not in reference
        and not any(runnable(info) for _, info, _ in code_blocks(p.read_text()))
    ]
    assert not missing, f"pages without a runnable ```python example: {missing}"


# ---------------------------------------------------------------------------- examples run
@pytest.mark.parametrize("page", example_pages(), ids=_page_id)
def test_page_examples_run(page: Path, tmp_path, monkeypatch):
    text = page.read_text()
    blocks = [(n, code) for n, info, code in code_blocks(text) if runnable(info)]
    if page.name == "README.md":
        substituted = []
        for n, code in blocks:
            for old, new in README_SUBSTITUTIONS.items():
                code = code.replace(old, new)
            substituted.append((n, code))
        blocks = substituted
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")
    namespace: dict = {"__name__": "__docs_example__"}
    for n, code in blocks:
        try:
            exec(compile(code, f"{_page_id(page)}:{n}", "exec"), namespace)
        except Exception:  # noqa: BLE001 - report the page, the line and the block
            pytest.fail(
                f"the ```python block at {_page_id(page)}:{n} failed:\n{code}\n\n"
                f"{traceback.format_exc()}",
                pytrace=False,
            )


# ---------------------------------------------------------------------------- CLI page coverage
def _cli_hook():
    spec = importlib.util.spec_from_file_location("docs_cli_help", DOCS / "_hooks" / "cli_help.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cli_page_documents_every_subcommand_and_flag():
    hook = _cli_hook()
    problems = hook.coverage_problems((DOCS / "cli.md").read_text())
    assert not problems, "docs/cli.md is out of date with torchrl_pcm.cli.build_parser():\n" + "\n".join(problems)


def test_cli_coverage_check_catches_omissions():
    hook = _cli_hook()
    text = (DOCS / "cli.md").read_text()
    global_flags, commands = hook.parser_surface()
    assert {"collect", "train", "true-value", "quickstart"} <= set(commands)
    # drop one flag from its section: reported
    name = "train"
    flag = commands[name][-1]
    heading = f"## `torchrl-pcm {name}`"
    start = text.index(heading)
    nxt = text.find("\n## ", start + len(heading))
    section = text[start: nxt if nxt != -1 else len(text)]
    pruned = text.replace(section, re.sub(r"`" + re.escape(flag) + r"(?![\w-])[^`]*`", "", section))
    assert any(flag in p for p in hook.coverage_problems(pruned))
    # a table row for a flag that does not exist: reported
    stale = text.replace(heading, heading + "\n\n| `--no-such-flag` | x |\n", 1)
    assert any("--no-such-flag" in p for p in hook.coverage_problems(stale))
    # the generated help names every subcommand
    generated = hook.help_markdown()
    for command in commands:
        assert f"torchrl-pcm {command} --help" in generated


# ---------------------------------------------------------------------------- API page coverage
# modules that only re-export another module's names (documented there)
REEXPORT_MODULES: dict[str, str] = {}


def _public_modules() -> list[str]:
    out = []
    for path in sorted((REPO / "torchrl_pcm").rglob("*.py")):
        parts = path.relative_to(REPO).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts) or "builtin_data" in parts:
            continue
        out.append(".".join(parts))
    return out


def test_api_page_covers_every_module_and_top_level_name():
    import torchrl_pcm

    text = (DOCS / "api.md").read_text()
    rendered = set(re.findall(r"^:::\s+([\w.]+)", text, re.M))
    missing = [m for m in _public_modules() if m not in rendered and m not in REEXPORT_MODULES]
    assert not missing, f"docs/api.md has no '::: MODULE' for {missing}"
    for alias, target in REEXPORT_MODULES.items():
        assert target in rendered and f"`{alias}`" in text, f"docs/api.md should point {alias} to {target}"
    names = [n for n in torchrl_pcm.__all__ if n != "__version__"]
    unlisted = [n for n in names if f"`pcm.{n}`" not in text]
    assert not unlisted, f"docs/api.md's top-level table lacks {unlisted} (torchrl_pcm.__all__)"


# ---------------------------------------------------------------------------- the site builds
def test_site_builds_strict(tmp_path, monkeypatch, caplog):
    """``mkdocs build --strict``, in-process (torch is already imported: saves seconds)."""
    for module in ("mkdocs", "mkdocstrings", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed (pip install -e '.[dev]' installs the docs tools)")
    from mkdocs.commands.build import build
    from mkdocs.config import load_config
    from mkdocs.exceptions import Abort

    site = tmp_path / "site"
    monkeypatch.chdir(REPO)  # the griffe extension path in mkdocs.yml is relative to the repo
    caplog.set_level(logging.WARNING)
    config = load_config(str(REPO / "mkdocs.yml"), strict=True, site_dir=str(site))
    try:
        build(config)
    except Abort as err:
        warnings = "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)
        pytest.fail(f"mkdocs build --strict failed: {err}\n{warnings}", pytrace=False)
    logged = [r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING]
    assert not logged, "mkdocs build logged warnings:\n" + "\n".join(logged)
    cli_html = (site / "cli" / "index.html").read_text()
    assert "torchrl-pcm train --help" in cli_html and "--max-updates" in cli_html
    api_html = (site / "api" / "index.html").read_text()
    for name in ("PolicyConditionedWorldModel", "TrajectoryDataset", "PCMEnv", "CEMController", "evaluate"):
        assert name in api_html, f"API reference lacks {name}"
    assert ":class:<code>" not in api_html, "a Sphinx role was left unrendered"
    assert (site / "benchmarks" / "index.html").is_file()
