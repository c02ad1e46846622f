"""The documentation's links and the committed results point at things that are there: a
README table that links a result file, or a result that names its per-image file, is only worth
something if a reader can open it."""
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted([ROOT / "README.md", ROOT / "benchmarks" / "README.md",
               *(ROOT / "docs").glob("*.md"), *(ROOT / "scenecode_graph" / "models").glob("*.md")])
LINK = re.compile(r"\]\(([^)\s]+)\)")


def heading_anchors(path: Path) -> set:
    """GitHub's anchors of a markdown file's headings: lower case, punctuation dropped, spaces
    to hyphens, "-1", "-2", ... after repeats; lines in fenced code are no headings."""
    anchors, fenced = set(), False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif line.startswith("#") and not fenced:
            text = line.lstrip("#").strip().lower()
            anchor = base = re.sub(r"[^\w\- ]", "", text).replace(" ", "-")
            repeat = 0
            while anchor in anchors:
                repeat += 1
                anchor = f"{base}-{repeat}"
            anchors.add(anchor)
    return anchors


def local_links(path: Path):
    for target in LINK.findall(path.read_text()):
        if not re.match(r"[a-z]+:", target):  # http:, https:, mailto: are not checked here
            yield target


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_local_link_resolves(doc):
    missing = []
    for target in local_links(doc):
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part) if file_part else doc
        if not dest.exists():
            missing.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in heading_anchors(dest):
            missing.append(target)
    assert not missing, f"{doc.relative_to(ROOT)} links to what is not there: {missing}"


def test_heading_anchors_follow_github(tmp_path):
    doc = ROOT / "benchmarks" / "README.md"
    assert "code-capacity-the-papers-figure-4-issue-3" in heading_anchors(doc)
    md = tmp_path / "x.md"
    md.write_text("# Usage\n```\n# not a heading\n```\n## Usage\n### A, b (c)!\n")
    assert heading_anchors(md) == {"usage", "usage-1", "a-b-c"}


def test_results_name_only_files_that_are_there():
    results = ROOT / "benchmarks" / "results"
    dangling = []
    for path in sorted(results.glob("*.json")):
        data = json.loads(path.read_text())
        if isinstance(data, dict) and isinstance(data.get("per_image"), str):
            if not (results / data["per_image"]).exists():
                dangling.append(f"{path.name} -> {data['per_image']}")
    assert not dangling, f"results naming a per-image file that is not committed: {dangling}"


def python_blocks(path: Path) -> list:
    """The ```python blocks of a markdown file, in order."""
    return re.findall(r"^```python\n(.*?)^```", path.read_text(), flags=re.S | re.M)


def test_the_factor_guide_runs_as_written(capsys):
    """docs/adding_a_factor.md's code, run block after block in one namespace as a reader
    would paste it: the worked example's residual and factor, its driver, and the map-graph
    example, which must put the depth factor into the geometry stage's graph."""
    blocks = python_blocks(ROOT / "docs" / "adding_a_factor.md")
    assert len(blocks) >= 4
    namespace = {"__name__": "guide"}
    for block in blocks:
        exec(compile(block, "docs/adding_a_factor.md", "exec"), namespace)
    assert "depth" in namespace["graph"].kinds
    assert namespace["result"].final_error < namespace["result"].errors[0]
    assert [r.stage for r in namespace["reports"]] == ["geometry", "semantics", "joint"]
    assert "FactorStats" in capsys.readouterr().out
