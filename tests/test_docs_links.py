"""The front door stays short and every figure stays findable: README.md at most 350 lines, results/
at most 30 curated files whose JSONs say where they come from, no job cache in git, and every
relative link and every results/ or experiments/ path named in the README and docs exists."""

import glob
import json
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "experiments").glob("*/README.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
PATH = re.compile(r"(?<![\w/.<>-])((?:results|experiments)/[^\s`'\")\]|<]*)")


def test_the_readme_is_a_front_door_of_at_most_350_lines():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 350


def test_results_holds_at_most_30_files_each_json_with_its_provenance():
    files = [p for p in (ROOT / "results").iterdir() if not p.name.startswith(".")]
    assert len(files) <= 30, sorted(p.name for p in files)
    for p in files:
        if p.suffix == ".json":
            data = json.loads(p.read_text())
            missing = {"commit", "machine", "command", "date"} - set(data)
            assert not missing, f"{p.name} lacks {sorted(missing)}"


def test_every_results_file_is_cited_by_the_readme_or_the_docs():
    text = "".join(p.read_text() for p in PAGES if "experiments" not in p.parts)
    uncited = [p.name for p in (ROOT / "results").iterdir() if f"results/{p.stem}" not in text]
    assert not uncited, uncited


def test_no_job_cache_is_tracked_by_git():
    """Job caches stay out of git, except a study's own runs kept on purpose so that it survives a change
    of machine (`experiments/<date>-<slug>/runs/`, explained by that experiment's README)."""
    try:
        tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    kept = re.compile(r"^experiments/[^/]+/runs/")
    stray = [f for f in tracked.splitlines() if f.endswith(".jobs.jsonl") and not (
        kept.match(f) and (ROOT / f.split("/runs/")[0] / "README.md").is_file())]
    assert not stray, stray


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    broken = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        path = (page.parent / target.split("#")[0]).resolve()
        if not path.exists():
            broken.append(target)
    assert not broken, broken


def _expand(token: str) -> list[str]:
    m = re.search(r"\{([^{}]*)\}", token)
    if not m:
        return [token]
    return [x for alt in m.group(1).split(",") for x in _expand(token[:m.start()] + alt + token[m.end():])]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_results_or_experiments_path_named_exists(page):
    """Paths in prose and commands (relative to the repository root): a file, a folder, a glob, or
    the `--out` stem of a report (`<stem>.json` / `<stem>.md`)."""
    missing = []
    for token in PATH.findall(page.read_text()):
        token = token.rstrip(".,;:")
        for path in _expand(token):
            if not (glob.glob(str(ROOT / path)) or any((ROOT / f"{path}{s}").exists() for s in (".json", ".md", "*"))
                    or glob.glob(str(ROOT / f"{path}*"))):
                missing.append(path)
    assert not missing, missing
