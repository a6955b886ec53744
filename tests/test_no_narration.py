"""The product speaks of what the system is, not of how it was made: no word that narrates the project's own
work (the sitting it was done in, the tracker entry that asked for it) in README.md, CHANGELOG.md, docs/*.md,
benchmarks/*.py, the packages' code (docstrings, comments, help strings) or the tests.

The words are spelt here in pieces, so that this file passes its own scan."""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SITTING, ENTRY = "ses" + "sion", "iss" + "ue"  # the two narration words

# Prose only: a word glued to an identifier character, a dot or a quote is code ("start_new_<word>", a class
# name, pytest's scope="<word>"), so the look-arounds leave it alone.
NARRATION = re.compile(
    rf"(?<![\w.\"'`])(?:this )?{SITTING}s?(?![\w\"'`])|\b{ENTRY} \d+|\bthe {ENTRY}\b", re.IGNORECASE)

PATTERNS = ("README.md", "CHANGELOG.md", "docs/*.md", "benchmarks/*.py", "btc_prep/**/*.py",
            "btc_model/**/*.py", "cli/*.py", "tests/**/*.py")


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


def test_the_pattern_tells_prose_from_code():
    prose = [f"{SITTING.title()} 4's scenes", f"as this {SITTING} measured", f"before {ENTRY} 17",
             f"what the {ENTRY} allows", f"{SITTING}s 2 and 3"]
    code = [f"subprocess.Popen(cmd, start_new_{SITTING}=True)", f"class Sparse{SITTING.title()}:",
            f'scope="{SITTING}"', f"requests.{SITTING}()", f"the `{SITTING}` argument", f"an {ENTRY} tracker",
            f"{ENTRY}s 3"]
    assert all(NARRATION.search(text) for text in prose)
    assert not any(NARRATION.search(text) for text in code)


def test_the_scan_covers_the_product_and_the_tests():
    names = {path.relative_to(REPO).as_posix() for path in scanned_files()}
    assert {"README.md", "tests/test_no_narration.py", "tests/conftest.py"} <= names
    assert any(name.startswith("docs/") for name in names)
    assert any(name.startswith("btc_model/sparse/") for name in names)
