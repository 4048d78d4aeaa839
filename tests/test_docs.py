"""Facts with one home stay in one home: the README's deviations section is a copy of
docs/deviations.md (run ``python tests/test_docs.py --fix`` to rewrite the copy)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- deviations: copied from docs/deviations.md -->", "<!-- end of deviations -->"


def the_list(deviations_md: str) -> str:
    """The numbered list of docs/deviations.md (without its introduction)."""
    start = re.search(r"^1\. ", deviations_md, re.M)
    assert start, "docs/deviations.md holds no numbered list"
    return deviations_md[start.start():].strip()


def readme_with_deviations(readme: str, deviations_md: str) -> str:
    """The README with the block between the markers replaced by the list of ``deviations_md``."""
    pattern = re.compile(re.escape(BEGIN) + r".*?" + re.escape(END), re.S)
    if not pattern.search(readme):
        raise AssertionError(f"README.md lacks the markers {BEGIN} ... {END}")
    return pattern.sub(lambda _: f"{BEGIN}\n{the_list(deviations_md)}\n{END}", readme)


def test_readme_deviations_equal_the_one_list():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    deviations = (ROOT / "docs" / "deviations.md").read_text(encoding="utf-8")
    assert readme_with_deviations(readme, deviations) == readme, \
        "README's deviations differ from docs/deviations.md: run `python tests/test_docs.py --fix`"


def test_no_other_copy_of_the_deviations_list():
    # the code points to the list instead of repeating it
    for path in (ROOT / "runtime").rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        assert "the one list in the code" not in text, path


if __name__ == "__main__" and "--fix" in sys.argv:
    readme_path = ROOT / "README.md"
    readme_path.write_text(readme_with_deviations(readme_path.read_text(encoding="utf-8"),
                                                  (ROOT / "docs" / "deviations.md").read_text(encoding="utf-8")),
                           encoding="utf-8")


ISSUE_NUMBER = re.compile(r"issue *[0-9]+", re.I)
"""A comment that cites a ticket tells a reader of the repository nothing: it states the rule instead."""


def test_no_source_file_cites_an_issue_number():
    found = [f"{path.relative_to(ROOT)}:{n}" for folder in ("train", "runtime", "interfaces", "tests")
             for path in sorted((ROOT / folder).rglob("*.py"))
             for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1) if ISSUE_NUMBER.search(line)]
    assert found == []
