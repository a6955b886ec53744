"""The product speaks of what the system is, not of how it was made: no "session", "issue N" or "the issue"
in README.md, CHANGELOG.md, docs/*.md, benchmarks/*.py or the packages' code (docstrings, comments, help
strings). tests/ is not scanned (pytest's scope="session" fixtures are real code there)."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# Prose only: a word glued to an identifier character, a dot or a quote is code ("start_new_session",
# "SparseSession", scope="session", `session`), so the look-arounds leave it alone.
NARRATION = re.compile(
    r"(?<![\w.\"'`])(?:this )?sessions?(?![\w\"'`])|\bissue \d+|\bthe issue\b", re.IGNORECASE)

PATTERNS = ("README.md", "CHANGELOG.md", "docs/*.md", "benchmarks/*.py", "btc_prep/**/*.py",
            "btc_model/**/*.py", "cli/*.py")


def scanned_files() -> list[Path]:
    files = {path for pattern in PATTERNS for path in REPO.glob(pattern) if path.is_file()}
    return sorted(files)


def narration_hits(files: list[Path]) -> list[str]:
    hits = []
    for path in files:
        for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
            for match in NARRATION.finditer(line):
                hits.append(f"{path.relative_to(REPO)}:{number}: {match.group(0)!r} in {line.strip()[:100]}")
    return hits


def test_the_product_does_not_narrate_its_history():
    hits = narration_hits(scanned_files())
    assert not hits, "narration words (state what the system is, not its history):\n" + "\n".join(hits)


def test_the_pattern_tells_prose_from_code(tmp_path):
    prose = ["Session 4's scenes", "as this session measured", "before issue 17", "what the issue allows",
             "sessions 2 and 3"]
    code = ["subprocess.Popen(cmd, start_new_session=True)", "class SparseSession:", 'scope="session"',
            "requests.session()", "the `session` argument", "an issue tracker", "issues 3"]
    assert all(NARRATION.search(text) for text in prose)
    assert not any(NARRATION.search(text) for text in code)


def test_the_scan_covers_the_product():
    names = {path.relative_to(REPO).as_posix() for path in scanned_files()}
    assert "README.md" in names
    assert any(name.startswith("docs/") for name in names)
    assert any(name.startswith("btc_model/sparse/") for name in names)
    assert not any(name.startswith("tests/") for name in names)
