"""The documentation cannot drift from the code.

* ``docs/cli.md`` documents every subcommand, option and configuration key of the real
  parser, each option in its own subcommand's section, and nothing the parser lacks;
* every relative link in ``README.md`` and ``docs/*.md`` points at a file that exists, and
  every ``#anchor`` at a heading of its page;
* the README stays a front page.

When the CLI grows, regenerate the reference: ``python scripts/make_cli_reference.py``.
"""
from __future__ import annotations

import argparse
import importlib.util
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CLI_MD = ROOT / "docs" / "cli.md"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 160  # a front page (issue 11: about 100-150 lines); the rest lives in docs/

_LINK = re.compile(r"(?<!!)\[([^\]]*)\]\(([^)\s]+)\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_SECTION = re.compile(r"^## `(fabplace(?: [a-z0-9_-]+)*)`\s*$", re.M)


def _load_generator():
    spec = importlib.util.spec_from_file_location("make_cli_reference", ROOT / "scripts" / "make_cli_reference.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


GEN = _load_generator()


def _parser() -> argparse.ArgumentParser:
    from fabplace.cli import build_parser

    return build_parser()


def _sections(text: str) -> dict[str, str]:
    """``"fabplace evaluate"`` -> the text of its ``## `fabplace evaluate` `` section."""
    marks = list(_SECTION.finditer(text))
    return {m.group(1): text[m.end(): marks[i + 1].start() if i + 1 < len(marks) else len(text)]
            for i, m in enumerate(marks)}


def missing_from_reference(parser: argparse.ArgumentParser, text: str) -> list[str]:
    """What the parser has and the reference text lacks (empty when the page is complete).

    Each subcommand needs its own section, and each of its option strings (``--out``,
    ``-v``) and positionals must appear, in backticks, inside that section.
    """
    sections = _sections(text)
    missing = []
    for cmd in GEN.walk_commands(parser):
        body = sections.get(cmd.name)
        if body is None:
            missing.append(f"section `{cmd.name}`")
            continue
        for action in GEN.documented_actions(cmd.parser):
            names = action.option_strings or [action.metavar or action.dest]
            missing += [f"{cmd.name} {n}" for n in names if f"`{n}`" not in body]
    return missing


def test_cli_reference_documents_every_subcommand_and_option():
    missing = missing_from_reference(_parser(), CLI_MD.read_text(encoding="utf-8"))
    assert not missing, (f"docs/cli.md lacks {missing}; regenerate it: python scripts/make_cli_reference.py")


def test_cli_reference_has_no_stale_subcommand():
    documented = set(_sections(CLI_MD.read_text(encoding="utf-8")))
    real = {c.name for c in GEN.walk_commands(_parser())}
    assert documented == real, (f"docs/cli.md documents {sorted(documented - real)} that the parser lacks "
                                f"and lacks {sorted(real - documented)}; rerun scripts/make_cli_reference.py")


def test_cli_reference_documents_every_configuration_key():
    from fabplace.config import describe_config

    text = CLI_MD.read_text(encoding="utf-8")
    missing = [r["key"] for r in describe_config() if f"| `{r['key']}` |" not in text]
    assert not missing, f"docs/cli.md lacks configuration keys {missing}; rerun scripts/make_cli_reference.py"


def test_checker_catches_an_option_the_docs_lack():
    """The check above can fail: a parser grown by one option is reported, by name."""
    parser = _parser()
    text = GEN.render(parser)
    assert missing_from_reference(parser, text) == []
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    sub.choices["query"].add_argument("--brand-new-option", help="not in the docs yet")
    sub.add_parser("brand-new-command", help="not in the docs yet")
    assert missing_from_reference(parser, text) == ["fabplace query --brand-new-option",
                                                    "section `fabplace brand-new-command`"]


def test_generator_output_covers_the_parser_and_fills_in_help():
    text = GEN.render()
    assert missing_from_reference(_parser(), text) == []
    assert "%(" not in text and "%%" not in text  # argparse placeholders expanded
    # e.g. the default and the choices of one option, as --help shows them
    evaluate = _sections(text)["fabplace evaluate"]
    assert re.search(r"\| `--top-k-clusters` \| `TOP_K_CLUSTERS` \| `auto` \|", evaluate)
    assert "`{sift,orb}`" in evaluate


def _slug(heading: str) -> str:
    """GitHub's heading anchor: markup dropped, lower case, punctuation removed, spaces -> '-'."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link keeps its text
    text = text.replace("`", "").strip().lower()
    text = "".join(ch for ch in text if ch.isalnum() or ch in " -_")
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    anchors, counts, fenced = set(), {}, False
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        m = None if fenced else _HEADING.match(line)
        if m:
            slug = _slug(m.group(2))
            n = counts.get(slug, 0)
            counts[slug] = n + 1
            anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def _links(path: Path) -> list[tuple[int, str]]:
    out, fenced = [], False
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
            continue
        if not fenced:
            out += [(lineno, m.group(2)) for m in _LINK.finditer(re.sub(r"`[^`]*`", "", line))]
    return out


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """Relative links of a Markdown page whose file (or ``#anchor`` heading) does not exist,
    or that leave ``root`` (a clone of the repository would not have the target)."""
    path, root = path.resolve(), root.resolve()
    bad = []
    for lineno, target in _links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto: ...
            continue
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{path.relative_to(root)}:{lineno}: {target}"
        if not dest.exists():
            bad.append(f"{where} (no such file)")
        elif not dest.is_relative_to(root):
            bad.append(f"{where} (outside the repository: a clone would not have it)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{where} (no such heading)")
    return bad


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    assert broken_links(page) == []


def test_link_checker_reports_missing_files_and_headings(tmp_path):
    root = tmp_path / "repo"
    root.mkdir()
    (tmp_path / "outside.md").write_text("# Outside\n", encoding="utf-8")
    page = root / "page.md"
    (root / "other.md").write_text("# Other page\n\n## A `code` heading\n", encoding="utf-8")
    page.write_text("[ok](other.md) [ok](other.md#a-code-heading) [ok](#top) [web](https://x.org/y)\n"
                    "[gone](missing.md) [bad anchor](other.md#nowhere) [out](../outside.md)\n"
                    "`[in code](missing.md)`\n\n# Top\n", encoding="utf-8")
    assert broken_links(page, root) == [
        "page.md:2: missing.md (no such file)",
        "page.md:2: other.md#nowhere (no such heading)",
        "page.md:2: ../outside.md (outside the repository: a clone would not have it)",
    ]


def test_every_docs_page_is_listed_in_the_index():
    index = (ROOT / "docs" / "index.md").read_text(encoding="utf-8")
    pages = [p.name for p in PAGES[1:] if p.name != "index.md"]
    assert [p for p in pages if f"]({p})" not in index] == []


def test_readme_is_a_front_page_linking_the_docs():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    n_lines = len(text.splitlines())
    assert n_lines <= README_MAX_LINES, (f"README.md has {n_lines} lines: keep it a front page and move "
                                         "details into docs/ (guide.md, cli.md, results.md)")
    for page in ("docs/guide.md", "docs/cli.md", "docs/results.md", "docs/index.md"):
        assert f"]({page}" in text, f"README.md does not link {page}"


def test_readme_keeps_the_ci_command():
    """The README's test command is exactly what .ci/run runs."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").strip().splitlines()[-1]
    assert ci.startswith("python3 -m venv")
    assert f"```\n{ci}\n```" in (ROOT / "README.md").read_text(encoding="utf-8")
