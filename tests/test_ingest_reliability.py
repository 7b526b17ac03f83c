"""pipeline ingest on bad input (issue 13): every read, decode or range problem is that input's reject naming the
file (and the field) at fault, never a whole-run abort or a traceback; a bad --out is a clear error; colliding
keys overwrite nothing; the ingest removes only what it wrote; its pool workers die with it; an interrupted
rerun leaves no manifest beside shards that no longer match it."""

import io
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pipeline import ingest
from pipeline.shards.writer import sha256_file
from pipeline.synth import daimler as synth_daimler

from conftest import render_tree

SIZE = 48                                  # raw = stored size: no resize, the raw bytes are kept
GOOD = "Town01/episode_0000"               # the episode every damaged copy starts from


def index(out: Path) -> pd.DataFrame:
    files = sorted(out.glob("*-*.parquet"))
    return pd.concat([pd.read_parquet(p) for p in files], ignore_index=True)


def rejects(out: Path) -> pd.DataFrame:
    return pd.read_parquet(out / "rejects.parquet")


@contextmanager
def deadline(seconds: float):
    """Fail (rather than hang) when the block takes longer than `seconds`."""
    def expired(*_):
        raise TimeoutError(f"still running after {seconds} s")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


@pytest.fixture(scope="module")
def good_tree(tmp_path_factory) -> Path:
    """3 episodes x 2 frames that ingest without a reject."""
    return render_tree(tmp_path_factory.mktemp("good") / "raw", 3, 2, size=SIZE, seed=3)


# --- the bad tree: damaged copies of one good episode, one damage each ------------------------------

def _params(ep: Path, edit) -> None:
    (ep / "params.txt").write_text(edit((ep / "params.txt").read_text()))


def _set(name, value):
    return lambda ep: _params(ep, lambda t: "".join(f"{name}: {value}\n" if line.startswith(f"{name}:")
                                                    else line + "\n" for line in t.splitlines()))


def _npy_bytes(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _depth(fill):
    return lambda ep: (ep / "RightDepth_000000.npy").write_bytes(_npy_bytes(np.full((SIZE, SIZE), fill, np.float32)))


def _relink(name, target):
    def damage(ep):
        (ep / name).unlink(missing_ok=True)
        (ep / name).symlink_to(target)
    return damage


def _pair_as(frame: str):
    """A copy of frame 000000 (images and depth) under another frame name (bytes: any name a file system holds)."""
    def damage(ep):
        for kind, ext in ((b"LeftRGB_", b".png"), (b"RightRGB_", b".png"), (b"LeftDepth_", b".npy"),
                          (b"RightDepth_", b".npy")):
            shutil.copy(os.path.join(os.fsencode(ep), kind + b"000000" + ext),
                        os.path.join(os.fsencode(ep), kind + os.fsencode(frame) + ext))
    return damage


# episode number -> (what is damaged, key of the rejected frame(s) or "" for a folder, kind, file, field)
DAMAGE = {
    1: ("params.txt not UTF-8", lambda ep: (ep / "params.txt").write_bytes(b"fov: 90\xff\n"), "params_unreadable",
        "params.txt", ""),
    2: ("fov 180", _set("fov", "180"), "params_out_of_range", "params.txt", "'fov'"),
    3: ("fov 0", _set("fov", "0"), "params_out_of_range", "params.txt", "'fov'"),
    4: ("fov 1e-6", _set("fov", "1e-6"), "params_out_of_range", "params.txt", "'fov'"),
    5: ("fov 5, implausible", _set("fov", "5"), "params_out_of_range", "params.txt", "fov_range_deg"),
    6: ("pitch 1e5", _set("pitch", "1e5"), "params_out_of_range", "params.txt", "'pitch'"),
    7: ("pitch 90", _set("pitch", "-90"), "params_out_of_range", "params.txt", "'pitch'"),
    8: ("yaw 5", _set("yaw", "5"), "params_unsupported", "params.txt", "'yaw'"),
    9: ("roll -3", _set("roll", "-3"), "params_unsupported", "params.txt", "'roll'"),
    10: ("fov given twice", lambda ep: _params(ep, lambda t: t + "fov: 60\n"), "params_duplicate_field",
         "params.txt", "'fov'"),
    11: ("fov only in a comment", lambda ep: _params(ep, lambda t: t.replace("fov:", "# fov:")),
         "params_missing_field", "params.txt", "'fov'"),
    12: ("position 1e300", _set("x", "1e300"), "params_out_of_range", "params.txt", "'b = |(x, y, z)|'"),
    13: ("zero baseline", lambda ep: [_set(n, "0")(ep) for n in "xyz"], "params_out_of_range", "params.txt",
         "'b = |(x, y, z)|'"),
    14: ("depth all inf", _depth(np.inf), "no_reference_pixel", "RightDepth_000000.npy", ""),
    15: ("depth all NaN", _depth(np.nan), "no_reference_pixel", "RightDepth_000000.npy", ""),
    16: ("depth not an array", lambda ep: (ep / "RightDepth_000000.npy").write_bytes(b"\x93NUMPY garbage"),
         "corrupt_depth", "RightDepth_000000.npy", ""),
    17: ("depth a dangling link", _relink("RightDepth_000000.npy", "gone.npy"), "broken_link",
         "RightDepth_000000.npy", ""),
    18: ("right PNG garbage", lambda ep: (ep / "RightRGB_000000.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"x" * 99),
         "truncated_image", "RightRGB_000000.png", ""),
    19: ("left PNG a link loop", _relink("LeftRGB_000000.png", "LeftRGB_000000.png"), "broken_link",
         "LeftRGB_000000.png", ""),
    20: ("right PNG a dangling link", _relink("RightRGB_000000.png", "nowhere.png"), "broken_link",
         "RightRGB_000000.png", ""),
    22: ("pitch 89.9, implausible", _set("pitch", "89.9"), "params_out_of_range", "params.txt", "max_pitch_deg"),
    23: ("right camera on the left", _set("y", "-0.5"), "params_out_of_range", "params.txt", "'y'"),
    21: ("left PNG a folder", lambda ep: [(ep / "LeftRGB_000000.png").unlink(), (ep / "LeftRGB_000000.png").mkdir()],
         "missing_file", "LeftRGB_000000.png", "not a regular file"),
}


def _key(episode: int, frame: str = "00000") -> str:
    return f"Town01-ep{episode:04d}-f{frame}"


@pytest.fixture(scope="module")
def bad_tree(good_tree, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bad") / "raw"
    shutil.copytree(good_tree, root)
    for n, (_, damage, *_rest) in DAMAGE.items():
        ep = root / "Town01" / f"episode_{n:04d}"
        shutil.copytree(good_tree / GOOD, ep)
        for p in ep.glob("*_000001.*"):   # one frame per damaged episode
            p.unlink()
        damage(ep)
    (root / "Town01" / "episode_0090").symlink_to("episode_0090")                 # a link loop for an episode
    (root / "Town09").symlink_to("Town09")                                        # ... for a town
    (root / "Town08").symlink_to("missing")                                       # a dangling town link
    shutil.copytree(good_tree / GOOD, root / os.fsdecode(b"Town\xff") / "episode_0091")   # a town name not UTF-8
    ep = root / "Town01" / "episode_0092"
    shutil.copytree(good_tree / GOOD, ep)
    _pair_as(os.fsdecode(b"\xfe"))(ep)                                            # a frame name not UTF-8
    _pair_as("1")(ep)                                                             # frame 1 meets frame 000001
    _pair_as("")(ep)                                                              # LeftRGB_.png: frame ""
    for town in ("Town 7", "Town_7"):                                             # keys Town_7-ep0007-f*
        shutil.copytree(good_tree / GOOD, root / town / "episode_0007")
    ep = root / "Town01" / "episode_0093"
    shutil.copytree(good_tree / GOOD, ep)
    _params(ep, lambda t: "# fov: 10\n" + t)                                      # a comment is not a value
    return root


@pytest.fixture(scope="module")
def bad_out(bad_tree, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bad_out")
    ingest.ingest("cvgl", bad_tree, out, ingest.make_config({"size": SIZE, "shard_size": 5}), progress=False)
    return out


@pytest.mark.parametrize("episode", sorted(DAMAGE), ids=[DAMAGE[n][0] for n in sorted(DAMAGE)])
def test_each_bad_input_is_its_own_reject_naming_the_file_and_field(bad_out, episode):
    what, _, kind, file, field = DAMAGE[episode]
    mine = rejects(bad_out)[lambda r: r.key == _key(episode)]
    assert len(mine) == 1, f"{what}: {mine.to_dict('records')}"
    reason = mine.reason.iloc[0]
    assert mine.kind.iloc[0] == kind, reason
    assert reason.startswith(f"Town01/episode_{episode:04d}/{file}") and field in reason, reason
    assert _key(episode) not in set(index(bad_out).key)


def test_folders_that_cannot_be_walked_are_rejects_with_reasons(bad_out):
    by_source = rejects(bad_out).set_index("source")
    assert "a loop of symbolic links" in by_source.reason["Town01/episode_0090"]
    assert "a loop of symbolic links" in by_source.reason["Town09"]
    assert by_source.kind["Town08"] == "broken_link"
    assert by_source.reason["Town\\xff"] == "Town\\xff: the folder name is not UTF-8"
    name = "Town01/episode_0092/LeftRGB_\\xfe.png"
    assert by_source.kind[name] == "bad_file_name" and by_source.reason[name].startswith(name)


def test_colliding_keys_are_both_rejected_naming_both_files(bad_out):
    r = rejects(bad_out)
    frame = r[r.key == "Town01-ep0092-f00001"]
    assert sorted(frame.source) == ["Town01/episode_0092/LeftRGB_000001.png", "Town01/episode_0092/LeftRGB_1.png"]
    assert all(src in why for src in frame.source for why in frame.reason), list(frame.reason)
    towns = r[r.key == "Town_7-ep0007-f00000"]
    assert sorted(towns.source) == ["Town 7/episode_0007/LeftRGB_000000.png", "Town_7/episode_0007/LeftRGB_000000.png"]
    assert all("Town 7/" in why and "Town_7/" in why and why.startswith(src)
               for src, why in zip(towns.source, towns.reason))
    assert set(towns.kind) == set(frame.kind) == {"duplicate_key"}
    assert not {"Town01-ep0092-f00001", "Town_7-ep0007-f00000"} & set(index(bad_out).key)


def test_good_inputs_beside_bad_ones_are_all_written(good_tree, bad_out):
    rows = index(bad_out).set_index("key")
    good = [f"Town0{t}-ep{e:04d}-f0000{f}" for t, e in ((1, 0), (2, 1), (3, 2)) for f in (0, 1)]
    assert set(good) <= set(rows.index)
    assert rows.source_left["Town01-ep0092-f"] == "Town01/episode_0092/LeftRGB_.png"          # frame ""
    assert rows.source_left["Town01-ep0092-f00000"] == "Town01/episode_0092/LeftRGB_000000.png"
    counts = json.loads((bad_out / "manifest.json").read_text())["counts"]
    assert counts["written"] + counts["rejected"] == counts["inputs_seen"]


def test_a_comment_line_is_not_a_value(good_tree, bad_out):
    fov = float((good_tree / GOOD / "params.txt").read_text().split("fov:")[1].split()[0])
    rows = index(bad_out).set_index("key")
    expected = SIZE / (2 * math.tan(math.radians(fov) / 2))        # fx of the real fov, not of the comment's 10
    assert fov != 10 and rows.fx[_key(93)] == pytest.approx(expected, rel=1e-12)
    assert rows.fx[_key(93)] == rows.fx[_key(0)]


def test_a_fifo_is_rejected_not_read(good_tree, tmp_path):
    root = shutil.copytree(good_tree, tmp_path / "raw")
    os.mkfifo(root / GOOD / "LeftRGB_000009.png")                  # reading it would block for ever
    os.mkfifo(root / GOOD / "RightRGB_000009.png")
    with deadline(60):
        ingest.ingest("cvgl", root, tmp_path / "out", ingest.make_config({"size": SIZE}), progress=False)
    r = rejects(tmp_path / "out")
    assert list(r.reason) == [f"{GOOD}/LeftRGB_000009.png: not a regular file"]


# --- --out ----------------------------------------------------------------------------------------------

def _unwritable(tmp_path: Path) -> Path:
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro / "out"
    path = Path("/sys/kernel/stereocal-test-out")    # root ignores modes; sysfs refuses a new folder
    try:
        path.mkdir()
    except OSError:
        return path
    path.rmdir()
    pytest.skip("no folder that this user cannot write")


@pytest.mark.parametrize("case", ["a file", "under a file", "not writable"])
def test_a_bad_out_is_a_clear_error(good_tree, tmp_path, capsys, case):
    (tmp_path / "f").write_text("mine")
    out = {"a file": tmp_path / "f", "under a file": tmp_path / "f" / "out"}.get(case) or _unwritable(tmp_path)
    code = ingest.main(["cvgl", "--root", str(good_tree), "--out", str(out), "--size", str(SIZE), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("pipeline ingest: error: --out ") and str(out) in err, err
    assert (tmp_path / "f").read_text() == "mine"


# --- what the ingest may remove ------------------------------------------------------------------------------

def test_only_the_ingests_own_files_are_removed(good_tree, tmp_path):
    out = tmp_path / "out"
    config = lambda n: ingest.make_config({"size": SIZE, "shard_size": n})
    ingest.ingest("cvgl", good_tree, out, config(1), progress=False)
    ours = sorted(p.name for p in out.glob("cvgl-*-*.tar"))
    replaced = [s for s in ours if not s.endswith("-000000.tar")][0]   # ours, then the user's: it has a sidecar
    users = {"notes.tmp": b"1", "_parts/mine.tmp": b"2", "cvgl-mine-1.tar": b"3", "cvgl-train-000099.tar": b"4",
             "cvgl-train-000000.tar.tmp": b"5", "manifest.json.tmp": b"6", replaced: b"7"}
    for rel, data in users.items():
        (out / rel).write_bytes(data)
    ingest.ingest("cvgl", good_tree, out, config(100), progress=False)   # fewer, larger shards: the old ones go
    left = {p.name for p in out.glob("cvgl-*-*.tar")}
    kept = {s for s in ours if s.endswith("-000000.tar")}   # the new plan's shards
    assert left == {"cvgl-mine-1.tar", "cvgl-train-000099.tar", replaced} | kept
    assert all((out / rel).read_bytes() == data for rel, data in users.items())
    assert not [p for p in (out / "_parts").glob("*.json") if p.name[:-5] not in left]


def test_an_interrupted_rerun_leaves_no_manifest_for_other_shards(good_tree, tmp_path, monkeypatch):
    out = tmp_path / "out"
    ingest.ingest("cvgl", good_tree, out, ingest.make_config({"size": SIZE, "shard_size": 1}), progress=False)
    build = ingest.build_shard
    calls = []

    def dies_after_one(task):   # a rerun with another --size, killed after its first shard
        if calls:
            raise KeyboardInterrupt
        calls.append(task["name"])
        return build(task)

    monkeypatch.setattr(ingest, "build_shard", dies_after_one)
    with pytest.raises(KeyboardInterrupt):
        ingest.ingest("cvgl", good_tree, out, ingest.make_config({"size": 32, "shard_size": 1}), progress=False)
    assert calls
    manifest = out / "manifest.json"
    if manifest.exists():   # a manifest may only describe the shards beside it
        for split in json.loads(manifest.read_text())["splits"].values():
            for shard in split["shards"]:
                assert sha256_file(out / shard["path"]) == shard["sha256"], shard["path"]


# --- no process outlives the ingest ------------------------------------------------------------------------------

def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                kids.append(int(stat.parent.name))
        except (OSError, IndexError, ValueError):
            continue
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _busy(pid: int) -> bool:
    """A pool worker that has started a task (build_shard's module, so torch, is loaded)."""
    try:
        return (b"multiprocessing.spawn" in Path(f"/proc/{pid}/cmdline").read_bytes()
                and b"libtorch" in Path(f"/proc/{pid}/maps").read_bytes())
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs Linux /proc")
def test_pool_workers_die_with_a_killed_ingest(good_tree, tmp_path):
    """SIGKILL an ingest with --workers 2 while both workers are in a task. The workers are stopped first, so none
    can end by itself (a finished task, a broken pipe): only the parent-death signal ends them."""
    cmd = [sys.executable, "-m", "pipeline.cli", "ingest", "cvgl", "--root", str(good_tree), "--out",
           str(tmp_path / "out"), "--size", "32", "--shard-size", "1", "--workers", "2", "--quiet"]
    with open(tmp_path / "stderr", "wb") as err:   # not a pipe: a worker left alive would hold it open
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
    kids, workers = [], []
    try:
        start = time.time()
        while time.time() - start < 120 and proc.poll() is None and len(workers) < 2:
            workers = [k for k in _children(proc.pid) if _busy(k)]
            time.sleep(0.005)
        assert len(workers) == 2, (tmp_path / "stderr").read_text()
        for k in workers:
            os.kill(k, signal.SIGSTOP)
        kids = _children(proc.pid)
        proc.kill()
        proc.wait()
        start = time.time()
        while time.time() - start < 5 and any(map(_alive, kids)):
            time.sleep(0.05)
        assert not [k for k in kids if _alive(k)], "processes of the killed ingest are still running"
    finally:
        proc.kill()
        for k in kids + workers:   # ours, started by this test's ingest
            if _alive(k):
                os.kill(k, signal.SIGKILL)


# --- Daimler camera JSON and the array release -------------------------------------------------------------------

DAIMLER_STEM = "town01_000000_000000"
CAMERA_DAMAGE = {   # frame -> (what, edit of the JSON dict or bytes, kind, field)
    1: ("baseline 1e268", ("extrinsic", "baseline", 1e268), "camera_out_of_range", "'extrinsic.baseline'"),
    2: ("u0 9e298", ("intrinsic", "u0", 9e298), "camera_out_of_range", "'intrinsic.u0'"),
    3: ("v0 negative", ("intrinsic", "v0", -3.0), "camera_out_of_range", "'intrinsic.v0'"),
    4: ("fx tiny", ("intrinsic", "fx", 1e-9), "camera_out_of_range", "'intrinsic.fx'"),
    5: ("fy huge", ("intrinsic", "fy", 1e9), "camera_out_of_range", "'intrinsic.fy'"),
    6: ("dx huge", ("intrinsic", "dx", -1e6), "camera_out_of_range", "'intrinsic.dx'"),
    7: ("x 1e300", ("extrinsic", "x", 1e300), "camera_out_of_range", "'extrinsic.x'"),
    8: ("pitch 100 rad", ("extrinsic", "pitch", 100.0), "camera_out_of_range", "'extrinsic.pitch'"),
    9: ("yaw 1 rad", ("extrinsic", "yaw", 1.0), "camera_unsupported", "'extrinsic.yaw'"),
    10: ("an integer beyond float", ("intrinsic", "fx", 10 ** 400), "camera_non_numeric", "'intrinsic.fx'"),
    11: ("not UTF-8", b'{"intrinsic": \xff}', "camera_unreadable", ""),
    12: ("deeply nested", b"[" * 100000, "camera_unreadable", ""),
}


@pytest.fixture(scope="module")
def daimler_out(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("daimler") / "raw"
    synth_daimler.write_daimler(root, 1, seed=4, width=128, height=64)
    name = lambda kind, folder, suffix, f: root / folder / "test" / "town01" / f"town01_000000_{f:06d}_{suffix}"
    kinds = [("left", "leftImg8bit", "leftImg8bit.png"), ("right", "rightImg8bit", "rightImg8bit.png"),
             ("disparity", "disparity", "disparity.png"), ("camera", "camera", "camera.json")]
    for f, (_, edit, *_rest) in CAMERA_DAMAGE.items():
        for kind in kinds:
            shutil.copy(name(*kind, 0), name(*kind, f))
        camera = name(*kinds[3], f)
        if isinstance(edit, bytes):
            camera.write_bytes(edit)
        else:
            data = json.loads(camera.read_text())
            data[edit[0]][edit[1]] = edit[2]
            camera.write_text(json.dumps(data))
    out = tmp_path_factory.mktemp("daimler_out")
    ingest.ingest("daimler", root, out, ingest.make_config({"size": 32}, "daimler"), progress=False)
    return out


@pytest.mark.parametrize("frame", sorted(CAMERA_DAMAGE), ids=[CAMERA_DAMAGE[f][0] for f in sorted(CAMERA_DAMAGE)])
def test_camera_json_out_of_range_is_a_reject_naming_file_and_field(daimler_out, frame):
    what, _, kind, field = CAMERA_DAMAGE[frame]
    key = f"town01_000000_{frame:06d}"
    mine = rejects(daimler_out)[lambda r: r.key == key]
    assert len(mine) == 1 and mine.kind.iloc[0] == kind, mine.to_dict("records")
    assert mine.reason.iloc[0].startswith(f"camera/test/town01/{key}_camera.json: ") and field in mine.reason.iloc[0]
    assert list(index(daimler_out).key) == [DAIMLER_STEM]


def test_array_release_rows_out_of_range_are_rejects(tmp_path):
    root, n = tmp_path / "npy", 6
    root.mkdir()
    values = {"fx": 40.0, "fy": 40.0, "U0": 15.5, "V0": 15.5, "baseline": 0.5, "disparity": 4.0, "x": 0.0,
              "y": 0.5, "z": 0.0, "pitch": 2.0, "xworld": 1.0, "yworld": 1.0, "zworld": 5.0}
    bad = {1: ("fx", 1e-9), 2: ("U0", 9e298), 3: ("baseline", 1e268), 4: ("pitch", 1e5), 5: ("y", np.nan)}
    for name, v in values.items():
        column = np.full(n, v)
        for i, (field, value) in bad.items():
            column[i] = value if field == name else column[i]
        np.save(root / f"{name}.npy", column)
    images = np.random.default_rng(0).integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)
    np.save(root / "left_img.npy", images)
    np.save(root / "right_img.npy", images)
    ingest.ingest("cvgl", root, tmp_path / "out", ingest.make_config({}), progress=False)
    r = rejects(tmp_path / "out").set_index("key")
    for i, (field, _) in bad.items():
        assert r.reason[f"npy-{i:07d}"].startswith(f"{field}.npy[{i}]: field '{field}'"), r.reason[f"npy-{i:07d}"]
    assert list(index(tmp_path / "out").key) == ["npy-0000000"]


# --- settings ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("overrides", [{"fov_range_deg": [0, 170]}, {"fov_range_deg": [100, 50]},
                                       {"fov_range_deg": [10, 180]}, {"baseline_range_m": [0, 1]},
                                       {"max_yaw_roll_deg": -1}, {"fov_range_deg": "10..170"}, {"size": "48"},
                                       {"fov_rnge_deg": [10, 170]}])
def test_bad_range_settings_are_errors(overrides):
    with pytest.raises(ingest.IngestError):
        ingest.make_config(overrides)


def test_the_fov_range_is_a_setting(good_tree, tmp_path):
    fovs = {p.parent.name: float(p.read_text().split("fov:")[1].split()[0])
            for p in sorted(good_tree.glob("*/episode_*/params.txt"))}
    low = sorted(fovs.values())[1]                            # keeps two of the three episodes
    config = ingest.make_config({"size": SIZE, "fov_range_deg": [low, 170.0]})
    manifest = ingest.ingest("cvgl", good_tree, tmp_path / "out", config, progress=False)
    r = rejects(tmp_path / "out")
    assert manifest["counts"]["written"] == 4 and len(r) == 2 and set(r.kind) == {"params_out_of_range"}
    assert all("fov_range_deg" in why for why in r.reason)
    assert manifest["config"]["fov_range_deg"] == [low, 170.0]


def test_an_episode_reachable_under_two_names_is_written_once(good_tree, tmp_path):
    """A link to an episode (or to one image) is the same input again: on main it was written twice, under two
    keys and one image hash, and the seed put the two copies in train and test."""
    root = shutil.copytree(good_tree, tmp_path / "raw", symlinks=True)
    (root / "Town02" / "episode_0050").symlink_to(root / "Town01" / "episode_0000", target_is_directory=True)
    manifest = ingest.ingest("cvgl", root, tmp_path / "out", ingest.make_config({"size": SIZE}), progress=False)
    r = rejects(tmp_path / "out")
    assert manifest["counts"]["written"] == 6 and list(r.kind) == ["duplicate_input"] * 2, r
    assert all(why.startswith("Town02/episode_0050/LeftRGB_") and "Town01/episode_0000/LeftRGB_" in why
               for why in r.reason), list(r.reason)
    rows = index(tmp_path / "out")
    assert not rows.left_sha256.duplicated().any()


def test_an_ingest_that_writes_no_sample_exits_non_zero(tmp_path):
    """Every input rejected: exit 2 with the reason, not exit 0 beside an empty set of shards."""
    from pipeline.synth import cvgl
    folder = cvgl.write_episode(tmp_path / "raw", "Town01", 0, 2, 48, seed=1)
    for png in folder.glob("*RGB_*.png"):
        png.write_bytes(b"not a png")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", "cvgl", "--root", str(tmp_path / "raw"),
                        "--out", str(tmp_path / "out"), "--size", "48", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stdout + r.stderr
    assert "no sample written" in r.stderr and "rejects.parquet" in r.stderr


@pytest.mark.parametrize("args, named", [
    (["--split", "train=nan,val=0.5,test=0.5"], "split"), (["--split", "train=0,val=0,test=0"], "split"),
    (["--split", "train=inf,val=0,test=0"], "split"), (["--seed", "-1"], "seed")])
def test_bad_split_and_seed_are_clear_errors(args, named, tmp_path):
    from pipeline.synth import cvgl
    cvgl.write_episode(tmp_path / "raw", "Town01", 0, 1, 48, seed=1)
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", "cvgl", "--root", str(tmp_path / "raw"),
                        "--out", str(tmp_path / "out"), "--size", "48", "--quiet", *args], capture_output=True,
                       text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr and named in r.stderr, r.stderr
    assert not (tmp_path / "out").exists()
