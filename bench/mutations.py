"""Mutation check: break the code on purpose, one known bug at a time, and list the tests that fail. Run by hand:

    .venv/bin/python bench/mutations.py [--only NAME ...] [--no-control] [--list]

Each mutation is a small text replacement in a copy of the repository (tracked and untracked, not ignored,
files), in a temporary folder that is removed afterwards; pytest then runs the named test files there, with
PYTHONPATH set to the copy. Prints JSON {mutation: [failing tests]}; "control" is the unmutated copy over every
named file and must list none. The first three are the mutations of issue 13, which the tests once let through.
Exit status 0 when every mutation fails at least one test and the control none, 1 otherwise; a replacement
whose text is no longer in the code is reported as "not applied" (the mutation needs updating), also 1.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

INTRINSICS = "    fx, fy, px, py = camera.matrix_to_intrinsics(K)\n"
PRINCIPAL = ("    principal = rescale_pixels(torch.stack([px, py], -1).unsqueeze(1), scale_x, scale_y, offset_x, "
             "offset_y)[:, 0]\n")
# name: (what it breaks, [(file, text, replacement)], test files). Each text must occur exactly once.
MUTATIONS = {
    "swap-pred-gt-disentangled": (
        "CalibrationLoss.forward's disentangled calls take ground truth and prediction the wrong way round",
        [("model/losses.py", "disentangled(floored, gt_phys, PARAMS)", "disentangled(gt_phys, floored, PARAMS)"),
         ("model/losses.py", "disentangled(pred_phys, gt_phys, VP_PARAMS)",
          "disentangled(gt_phys, pred_phys, VP_PARAMS)"),
         ("model/losses.py", "disentangled(pred_phys, gt_phys, WC_PARAMS)",
          "disentangled(gt_phys, pred_phys, WC_PARAMS)"),
         ("model/losses.py", "disentangled(pred_phys, gt_phys, DENSE_PARAMS)",
          "disentangled(gt_phys, pred_phys, DENSE_PARAMS)")],
        ["tests/test_losses.py"]),
    "principal-point-plus-half-px": (
        "the labels' principal point px is 0.5 px off (both readers' camera_parameters)",
        [("pipeline/sources/cvgl.py", INTRINSICS, INTRINSICS + "    px = px + 0.5\n"),
         ("pipeline/sources/daimler.py", INTRINSICS, INTRINSICS + "    px = px + 0.5\n")],
        ["tests/test_labels.py", "tests/test_daimler.py", "tests/test_cvgl_disparity.py"]),
    "naive-resize-px-times-s": (
        "camera.rescale_intrinsics moves the principal point by px' = px s instead of (px + 0.5) s - 0.5",
        [("model/camera.py", PRINCIPAL,
          "    principal = torch.stack([px * scale_x + (0.0 if offset_x is None else offset_x),\n"
          "                             py * scale_y + (0.0 if offset_y is None else offset_y)], -1)\n")],
        ["tests/test_daimler.py", "tests/test_labels.py", "tests/test_camera.py", "tests/test_cvgl_disparity.py"]),
    "disparity-decode-off-by-one": (
        "the 16-bit disparity decodes as p / 256 instead of (p - 1) / 256",
        [("pipeline/shards/schema.py", "    d -= 1.0\n", "    d -= 0.0\n")],
        ["tests/test_daimler.py"]),
    "middlebury-baseline-off": (
        "the Middlebury conversion writes a baseline 0.5 % too long",
        [("pipeline/convert.py", '"baseline": 0.193001}', '"baseline": 0.194}')],
        ["tests/test_daimler.py"]),
    "daimler-ingest-ignores-dx": (
        "the Daimler reader forgets the principal-point offset dx of the disparity",
        [("pipeline/sources/daimler.py", 'loaded["disparity"] + np.float32(dx) if dx else loaded["disparity"]',
          'loaded["disparity"]')],
        ["tests/test_daimler.py"]),
    "b-dropped-from-loss": (
        "the baseline loss's per-parameter MAE leaves b out",
        [("model/losses.py", 'losses["cam"] = (pred["params"] - gt_norm).abs().mean(-1)',
          'losses["cam"] = (pred["params"] - gt_norm)[:, [k for k, p in enumerate(PARAMS) if p != "b"]]'
          '.abs().mean(-1)')],
        ["tests/test_parallax.py"]),
    "parallax-input-zeroed": (
        "the parallax branch's CNN sees zeros instead of the displacement field",
        [("model/parallax.py", "return self.body(self.displacement(left, right, K, pitch).to(left.dtype))",
          "return self.body(self.displacement(left, right, K, pitch).to(left.dtype) * 0)")],
        ["tests/test_parallax.py"]),
}


def copy_repository(dest: Path) -> None:
    """The working tree's tracked and untracked (not ignored) files, as they are now, into dest."""
    listed = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-co", "--exclude-standard", "-z"],
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        source = ROOT / rel
        if source.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, dest / rel)


def apply(tree: Path, edits: list) -> str | None:
    """Apply the replacements in tree; None, or why one could not be applied."""
    for rel, text, replacement in edits:
        path = tree / rel
        code = path.read_text()
        if code.count(text) != 1:
            return f"not applied: {rel}: the text occurs {code.count(text)} times, not once: {text.strip()!r}"
        path.write_text(code.replace(text, replacement))
    return None


def failing_tests(tree: Path, files: list) -> list[str]:
    """pytest on the files in tree (the project's own options: not the slow tests); the failed test ids."""
    report = tree / "junit.xml"
    subprocess.run([sys.executable, "-m", "pytest", *files, "-q", "-p", "no:cacheprovider", "--junitxml",
                    str(report)], cwd=tree, env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True)
    if not report.exists():
        return ["pytest wrote no report (collection failed?)"]
    failed = []
    for case in ET.parse(report).iter("testcase"):
        if case.find("failure") is not None or case.find("error") is not None:
            failed.append(f"{case.get('classname', '').replace('.', '/')}.py::{case.get('name')}")
    report.unlink()
    return failed


def run_one(name: str | None, files: list) -> tuple[list | str, float]:
    """The failing tests of files in a fresh copy with mutation `name` (None: unmutated), and the seconds taken."""
    start = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="stereocal-mutation-") as tmp:
        tree = Path(tmp)
        copy_repository(tree)
        problem = apply(tree, MUTATIONS[name][1]) if name else None
        result = problem or failing_tests(tree, files)
    return result, time.monotonic() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", action="append", choices=sorted(MUTATIONS), help="run this mutation (repeatable)")
    parser.add_argument("--no-control", action="store_true", help="skip the unmutated control run")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    args = parser.parse_args(argv)
    if args.list:
        for name, (what, _, files) in MUTATIONS.items():
            print(f"{name}: {what} ({', '.join(files)})")
        return 0
    names = args.only or list(MUTATIONS)
    results, ok = {}, True
    if not args.no_control:
        files = sorted({f for n in names for f in MUTATIONS[n][2]})
        results["control"], seconds = run_one(None, files)
        ok &= results["control"] == []
        print(f"control: {len(results['control'])} failing in {seconds:.0f} s", file=sys.stderr)
    for name in names:
        results[name], seconds = run_one(name, MUTATIONS[name][2])
        ok &= isinstance(results[name], list) and len(results[name]) > 0
        print(f"{name}: {results[name] if isinstance(results[name], str) else len(results[name])} "
              f"failing in {seconds:.0f} s", file=sys.stderr)
    print(json.dumps(results, indent=1))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
