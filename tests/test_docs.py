"""The project's documents stand alone: README.md, docs/ and the user-visible text of the
code (docstrings, comments, messages) cite nothing a user of the project does not have
(files outside the repository, a design document, numbered sections of it, issues), and
every repository path they name in backticks exists.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Where the text a user reads lives: the documents, and the source of the packages and
# scripts (their docstrings and messages are what --help, errors and an IDE show).
SCANNED = sorted(
    {ROOT / "README.md", ROOT / "Makefile", ROOT / "pyproject.toml"}
    | set((ROOT / "docs").rglob("*.md"))  # docs/results/ too
    | {
        path
        for top in ("fedskill", "privacy", "audit", "benchmarks", "configs")
        for path in (ROOT / top).rglob("*")
        if path.suffix in {".py", ".md", ".yaml", ".yml", ".txt"} and "__pycache__" not in path.parts
    }
)

FORBIDDEN = {
    "a path outside the repository": re.compile(r"\.\./shared|(?<![\w.])\.\./[\w-]+/"),
    "the design document": re.compile(r"design\.md", re.IGNORECASE),
    "a section of the design document": re.compile(r"\bdesign:?\s+sections?\b", re.IGNORECASE),
    "an issue": re.compile(r"\bissues?\b", re.IGNORECASE),
    "the development machine": re.compile(r"development\s+machine", re.IGNORECASE),
}


def findings(path: Path) -> list[str]:
    found = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        for what, pattern in FORBIDDEN.items():
            if match := pattern.search(line):
                found.append(f"{path.relative_to(ROOT)}:{number}: cites {what} ({match.group(0)!r}): {line.strip()}")
    return found


def test_the_scan_covers_the_documents_and_the_packages() -> None:
    names = {path.relative_to(ROOT).as_posix() for path in SCANNED}
    assert {
        "README.md",
        "docs/dp.md",
        "docs/secagg.md",
        "docs/results/README.md",
        "fedskill/config/schema.py",
        "privacy/dp/calibration.py",
    } <= names
    assert any(name.startswith("audit/") for name in names)


@pytest.mark.parametrize(
    "line",
    [
        "Design section 6 fixes the rules",
        "Design: section 7.",
        "prototypes are trained with DP-SGD (design section 6)",
        "replays the attacks of review issue 12",
        "Measured on the shared 2-core development machine",
        "see ../shared/design.md and ../shared/paper/",
        "Targets (issue 2): local-model Jaccard",
    ],
)
def test_the_patterns_catch_the_old_references(line: str) -> None:
    assert any(pattern.search(line) for pattern in FORBIDDEN.values())


@pytest.mark.parametrize("line", ["the agent reaches the target", "within the target epsilon", "paper section 3.2"])
def test_the_patterns_leave_ordinary_text_alone(line: str) -> None:
    assert not any(pattern.search(line) for pattern in FORBIDDEN.values())


@pytest.mark.parametrize("path", SCANNED, ids=lambda path: path.relative_to(ROOT).as_posix())
def test_no_reference_a_user_cannot_follow(path: Path) -> None:
    found = findings(path)
    assert not found, "\n".join(found)


# A backticked repository path: `docs/dp.md`, `fedskill/model.py: SegmentEncoder`, ...
REPO_PATH = re.compile(r"`((?:README\.md|Makefile|(?:docs|fedskill|privacy|audit|benchmarks|configs|tests)/)[^`\s:]*)")


@pytest.mark.parametrize(
    "path",
    [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))],
    ids=lambda path: path.relative_to(ROOT).as_posix(),
)
def test_every_repository_path_a_document_names_exists(path: Path) -> None:
    missing = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        for name in REPO_PATH.findall(line):
            if re.search(r"[<>{}*]|NNN", name):
                continue  # a pattern (`clients/<id>/...`, `run{1,2}.json`), not a file
            if not (ROOT / name.rstrip(".,;")).exists():
                missing.append(f"{path.relative_to(ROOT)}:{number}: {name}")
    assert not missing, "\n".join(missing)


def _layout_table(readme: str) -> str:
    section = readme.split("\n## Layout\n", 1)[1]
    return section.split("\n## ", 1)[0]


def test_the_readmes_layout_names_every_package() -> None:
    """Each package of fedskill/, privacy/ and audit/ (the engines' included) has its row or its name in the table."""
    table = _layout_table((ROOT / "README.md").read_text(encoding="utf-8"))
    packages = sorted(
        init.parent.relative_to(ROOT).as_posix()
        for top in ("fedskill", "privacy", "audit")
        for init in (ROOT / top).rglob("__init__.py")
    )
    assert len(packages) >= 10, packages
    assert [package for package in packages if f"`{package}/`" not in table] == []
    assert "fedskill/train.py" in table and "fedskill/deploy/" in table  # the two engines


def test_the_layout_check_finds_a_package_the_table_does_not_name() -> None:
    table = _layout_table(
        "# x\n\n## Layout\n\n| `fedskill/` | all |\n\n## Next\n\n| `fedskill/rounds/` | not the layout |\n"
    )
    assert "`fedskill/rounds/`" not in table and "`fedskill/`" in table
