"""Facts with one home stay in one home: the README's deviations section is a copy of
docs/deviations.md (run ``python tests/project/test_docs.py --fix`` to rewrite the copy)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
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
        "README's deviations differ from docs/deviations.md: run `python tests/project/test_docs.py --fix`"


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


DOC_FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
BACKTICKED = re.compile(r"`([^`\s]+)`")
FENCED = re.compile(r"```.*?```", re.S)
PACKAGES = ("runtime", "train", "interfaces")
CHECKOUT_TOPS = {*PACKAGES, "docs", "tests", "data", ".ci"}
"""The top-level folders of the checkout that a path in the docs may start with (``runs/`` and
other outputs are not among them: they do not exist in a fresh clone)."""


def backticked_paths(markdown: str, tops: set[str]) -> list[str]:
    """The paths of the checkout written in backticks outside fenced code: a word with a ``/``
    whose first part is a top-level folder (``path::name`` and ``path:line`` keep the path)."""
    found = []
    for word in BACKTICKED.findall(FENCED.sub("", markdown)):
        word = word.rstrip(".,;:)")
        if "/" in word and word.split("/")[0] in tops and not any(c in word for c in "*<>{}$|"):
            found.append(word.split("::")[0].split(":")[0])
    return found


def backticked_names(markdown: str) -> list[str]:
    """The dotted names of the three packages written in backticks (``runtime.safety.cruise.cruise_step``)."""
    dotted = re.compile(r"`((?:%s)(?:\.[A-Za-z_]\w*)+)" % "|".join(PACKAGES))
    return dotted.findall(FENCED.sub("", markdown))


def _resolves(name: str) -> bool:
    """A module, or an attribute chain of the longest importable module prefix."""
    import importlib

    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attribute in parts[i:]:
            if not hasattr(obj, attribute):
                return False
            obj = getattr(obj, attribute)
        return True
    return False


def test_backticked_paths_finders_see_paths_and_only_paths():
    text = "`runtime/safety/envelope.py` and `docs/acc.md:12`, `runs/out.rrd`, `a/b`, `x`\n```\n`train/gone.py`\n```"
    assert backticked_paths(text, {"runtime", "docs"}) == ["runtime/safety/envelope.py", "docs/acc.md"]
    assert backticked_names("`runtime.safety.cruise.cruise_step`, `numpy.float32`") == ["runtime.safety.cruise.cruise_step"]
    assert _resolves("runtime.safety.cruise.cruise_step") and not _resolves("runtime.safety.cruise.no_such_rule")


def test_every_path_in_the_readme_and_docs_exists():
    missing = sorted({f"{doc.relative_to(ROOT)}: {path}" for doc in DOC_FILES
                      for path in backticked_paths(doc.read_text(encoding="utf-8"), CHECKOUT_TOPS)
                      if not (ROOT / path).exists()})
    assert missing == []


def test_every_module_and_name_in_the_readme_and_docs_exists():
    missing = sorted({f"{doc.relative_to(ROOT)}: {name}" for doc in DOC_FILES
                      for name in backticked_names(doc.read_text(encoding="utf-8")) if not _resolves(name)})
    assert missing == []
