"""The repository documents itself: docs/ exists where the code and README point, and its snippets run."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import webdataset as wds

from pipeline import ingest
from pipeline.decode import decode_sample
from pipeline.synth import daimler as synth_daimler

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
# Pointers to a contract outside the repository; spelt in pieces so that this file does not name them itself.
OUTSIDE = ("DESIGN" + ".md", ".." + "/shared")
CODE_FOLDERS = ("pipeline", "model", "viz", "bench", "tests")
DOCS_PATH = re.compile(r"\bdocs/[A-Za-z0-9_./-]*[A-Za-z0-9_]")
MD_LINK = re.compile(r"\]\(([^)\s]+)\)")
SNIPPET = re.compile(r"<!-- tests/test_docs.py runs the next block[^>]*-->\n```python\n(.*?)```", re.S)


def repository_files() -> list[Path]:
    """Tracked and untracked-but-not-ignored files (what a clone or the next commit holds)."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=ROOT,
                             capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):   # not a git checkout (e.g. an unpacked archive)
        skip = {".git", ".venv", "__pycache__", ".pytest_cache"}
        return [p for p in ROOT.rglob("*") if p.is_file() and not skip & set(p.relative_to(ROOT).parts)]
    return [ROOT / name for name in out.decode().split("\0") if name and (ROOT / name).is_file()]


def slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(markdown: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", markdown.read_text(), flags=re.S)   # a '#' in a code block is no heading
    return {slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.+)$", text, re.M)}


def test_no_file_points_outside_the_repository():
    files = repository_files()
    assert any(p.relative_to(ROOT).parts[0] == "docs" for p in files), "docs/ is not part of the repository"
    offenders = [f"{p.relative_to(ROOT)}: {word}" for p in files for word in OUTSIDE
                 if word.encode() in p.read_bytes()]
    assert not offenders, offenders


def test_docs_paths_named_in_readme_and_code_exist():
    named = {}
    for path in [ROOT / "README.md"] + [p for d in CODE_FOLDERS for p in sorted((ROOT / d).rglob("*.py"))]:
        for ref in DOCS_PATH.findall(path.read_text()):
            named.setdefault(ref, []).append(str(path.relative_to(ROOT)))
    sources = {src.split("/")[0] for refs in named.values() for src in refs}
    assert {"README.md", "pipeline", "model"} <= sources, f"too few pointers found: {named}"
    missing = {ref: where for ref, where in named.items() if not (ROOT / ref).exists()}
    assert not missing, missing


def test_markdown_links_resolve():
    """Every relative link of README.md and docs/*.md names an existing file, and its #anchor a heading there."""
    broken = []
    for page in [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]:
        for target in MD_LINK.findall(page.read_text()):
            if re.match(r"[a-z]+://", target):
                continue
            rel, _, anchor = target.partition("#")
            dest = (page.parent / rel).resolve() if rel else page
            if not dest.exists():
                broken.append(f"{page.name}: {target} (no such file)")
            elif anchor and dest.is_file() and anchor not in anchors(dest):
                broken.append(f"{page.name}: {target} (no heading #{anchor})")
    assert not broken, broken


@pytest.fixture(scope="module")
def daimler_shards(tmp_path_factory) -> Path:
    raw, out = tmp_path_factory.mktemp("docs_raw"), tmp_path_factory.mktemp("docs_shards")
    synth_daimler.write_daimler(raw, 1, seed=0, width=256, height=128)
    ingest.ingest("daimler", raw, out, ingest.make_config({"size": 64}, "daimler"), progress=False)
    return out


def test_shards_md_snippet_keeps_16bit_disparity(daimler_shards):
    blocks = SNIPPET.findall((DOCS / "shards.md").read_text())
    assert len(blocks) == 1, "docs/shards.md must mark exactly one block for this test"
    url = "SHARDS/daimler-test-000000.tar"
    assert url in blocks[0] and (daimler_shards / Path(url).name).exists()
    namespace = {}
    exec(compile(blocks[0].replace("SHARDS/", f"{daimler_shards}/"), "docs/shards.md", "exec"), namespace)

    raw = next(iter(wds.WebDataset(str(daimler_shards / Path(url).name), shardshuffle=False)))
    p = cv2.imdecode(np.frombuffer(raw["disp.png"], np.uint8), cv2.IMREAD_UNCHANGED)
    assert p.dtype == np.uint16 and p.max() > 255, "the test shard must hold 16-bit values above 255"
    d = namespace["d"]
    assert d.dtype == np.float32 and d.shape == p.shape
    np.testing.assert_array_equal(np.isnan(d), p == 0)
    np.testing.assert_allclose(d[p > 0], (p[p > 0].astype(np.float64) - 1) / 256, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(d, decode_sample(raw, images=False)["disp"])   # the project's own decoder
    assert np.nanmax(d) == (int(p.max()) - 1) / 256 > 1.0
    assert namespace["left"].shape == (64, 64, 3) and namespace["calib"]["key"] == raw["__key__"]

    # the page's reason for the handler: webdataset's own image decoding clips the map to 8 bits
    clipped = next(iter(wds.WebDataset(str(daimler_shards / Path(url).name), shardshuffle=False).decode("l8")))
    assert clipped["disp.png"].max() == 255


def test_the_outputs_doc_lists_the_files_flags_and_sources_written():
    """docs/calibration-outputs.md against the code: its files table is write_all's FILES, every flag a
    calibration carries (the schema's, calibrate's words for them) and every source value is documented."""
    import json

    from pipeline import calibration
    from pipeline.formats import text
    doc = (DOCS / "calibration-outputs.md").read_text()
    table = doc[doc.index("## Files"):doc.index("### The rig these files describe")]
    listed = {name for row in table.splitlines() if row.startswith("| `")
              for name in re.findall(r"`([^`]+)`", row.split("|")[1])}
    assert listed == set(calibration.FILES.values())
    schema = json.loads((DOCS / "calibration.schema.json").read_text())
    flags = set(schema["properties"]["flags"]["required"])
    assert flags == set(text.FLAG_WORDS)
    assert not [f for f in flags if f"`{f}`" not in doc]
    assert not [s for s in calibration.SOURCES if f"`{s}`" not in doc]
    assert set(schema["properties"]["parameters"]["properties"]["fx"]["properties"]["source"]["enum"]) == set(
        calibration.SOURCES)
