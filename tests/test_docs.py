"""The README and the docs: size, the quickstart, generated benchmark numbers, API pages.

The site itself is built by `mkdocs build --strict` in CI (`.ci/run`); these checks are the ones
that need no mkdocs and are cheap enough for every test run.
"""

import re
import sys
from pathlib import Path

import pytest

import jaxdrn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import run_all  # noqa: E402  (benchmarks/ is not a package)

sys.path.remove(str(ROOT / "benchmarks"))
README = ROOT / "README.md"
QUICKSTART = (
    "pip install -e . && python examples/reproduce_paper.py",
    "pip install -e '.[test]' && pytest",
)


def test_readme_is_short():
    n = len(README.read_text(encoding="utf-8"))
    assert n <= 15_000, f"README.md has {n} characters; at most 15,000 (move text into docs/)"


def test_readme_starts_with_the_two_quickstart_commands():
    text = README.read_text(encoding="utf-8")
    for command in QUICKSTART:
        assert command in text, f"README.md lacks the quickstart command {command!r}"
    # The first code block of the README is exactly the two commands.
    first = re.search(r"```\w*\n(.*?)```", text, re.S)
    assert first is not None, "README.md has no code block"
    assert first.group(1).strip().splitlines() == list(QUICKSTART)


def test_fill_blocks_replaces_marked_lines_only():
    begin = "<!-- BEGIN generated: speed (python benchmarks/run_all.py --report-only) -->"
    end = "<!-- END generated: speed -->"
    text = f"a `{begin}` quoted\n{begin}\nold\n{end}\nz\n"
    out = run_all.fill_blocks(text, {"speed": "| new |"})
    assert out == f"a `{begin}` quoted\n{begin}\n\n| new |\n\n{end}\nz\n"
    assert run_all.fill_blocks(out, {"speed": "| new |"}) == out  # idempotent
    with pytest.raises(ValueError, match="speed"):
        run_all.fill_blocks(text, {})


def test_constant_columns_are_stated_once():
    md = "| x | a | b |\n|---|---|---|\n| 1 | 5 | p |\n| 2 | 5 | q |\n| 3 | 5 | r |"
    assert run_all.collapse_constant_columns(md).splitlines() == [
        "All rows: a = 5.",
        "",
        "| x | b |",
        "|---|---|",
        "| 1 | p |",
        "| 2 | q |",
        "| 3 | r |",
    ]


def test_generated_blocks_are_current():
    """Benchmark numbers in README.md and docs/*.md are exactly what run_all renders from the
    result files: a hand edit, or a result re-run without `run_all.py --report-only`, fails."""
    rendered = run_all.blocks(run_all.measured(run_all.load_all(run_all.discover())))
    found = 0
    for path in run_all.doc_files():
        text = path.read_text(encoding="utf-8")
        for m in run_all.BLOCK.finditer(text):
            found += 1
            name = m["name"]
            assert name in rendered, f"{path.name}: block {name!r} has no renderer or results"
            assert m["body"].strip() == rendered[name].strip(), (
                f"{path.relative_to(ROOT)}: generated block {name!r} is stale or was edited by "
                "hand; run `python benchmarks/run_all.py --report-only`"
            )
    assert found >= 2  # at least the README's and the benchmarks page's headline tables


def _api_names() -> list[tuple[str, str]]:
    out = []
    for page in sorted((ROOT / "docs" / "api").glob("*.md")):
        # Directives inside HTML comments are notes for later, not rendered.
        text = re.sub(r"<!--.*?-->", "", page.read_text(encoding="utf-8"), flags=re.S)
        out += [(page.name, m) for m in re.findall(r"(?m)^::: jaxdrn\.(\w+)\s*$", text)]
    return out


def test_api_pages_name_existing_objects():
    names = _api_names()
    assert names, "docs/api/*.md hold no `::: jaxdrn.name` directives"
    missing = [f"{page}: jaxdrn.{n}" for page, n in names if not hasattr(jaxdrn, n)]
    assert not missing, f"API pages name objects jaxdrn does not have: {missing}"


def test_every_public_name_is_in_the_api_reference():
    documented = {n for _, n in _api_names()}
    public = {
        n
        for n in vars(jaxdrn)
        if not n.startswith("_") and not isinstance(getattr(jaxdrn, n), type(jaxdrn))
    }
    undocumented = sorted(public - documented)
    assert not undocumented, (
        f"public names missing from docs/api/*.md: {undocumented} (add `::: jaxdrn.NAME`)"
    )


def test_report_sections_render_from_the_results():
    """Each benchmark's own `markdown` renders its committed results without an error: the report
    falls back to a generic table when one fails, which would hide a broken section."""
    results = run_all.measured(run_all.load_all(run_all.discover()))
    rendered = []
    for name, result in results.items():
        fn = run_all.hook(name, "markdown")  # None where an optional peer is not installed
        if fn is not None:
            assert fn(result).strip(), name
            rendered.append(name)
    assert "limits" in rendered  # the performance targets' section (jax and jaxdrn only)
