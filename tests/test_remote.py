"""Shards over HTTP (pipeline/remote.py): train, eval, review and verify from a URL, against a real HTTP server
on 127.0.0.1 that the test starts, one that drops a connection mid-shard, and one that is gone."""

from __future__ import annotations

import functools
import http.server
import json
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pandas as pd
import pytest
import torch

from pipeline import cli, evaluate, remote, review, train, verify
from pipeline.loader import ShardError, make_loader, resolve_shards


class RangeHandler(http.server.SimpleHTTPRequestHandler):
    """A static server with Range requests (as nginx and object stores answer them), quiet; with drop_once, the
    first whole GET of each .tar (a shard streamed) sends its headers and half its body, then closes the
    connection: the reader must resume it from the byte it reached."""
    dropped: set = set()
    drop_once = False

    def log_message(self, *args):
        pass

    def do_GET(self):
        path = Path(self.translate_path(self.path))
        if not path.is_file():
            return super().do_GET()
        data = path.read_bytes()
        start = 0
        if "Range" in self.headers:
            first, _, last = self.headers["Range"].removeprefix("bytes=").partition("-")
            start, end = int(first), int(last) + 1 if last else len(data)
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{end - 1}/{len(data)}")
            data = data[start:end]
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        if self.drop_once and path.suffix == ".tar" and "Range" not in self.headers and path not in self.dropped:
            self.dropped.add(path)
            self.wfile.write(data[:len(data) // 2])
            self.wfile.flush()
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        self.wfile.write(data)


def serve(folder: Path, drop_once: bool = False):
    handler = type("Handler", (RangeHandler,), {"drop_once": drop_once, "dropped": set()})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(folder)))
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/"


@pytest.fixture(scope="module")
def served(shards_cvgl):
    server, url = serve(shards_cvgl)
    yield url
    server.shutdown()


def _train(shards: str, out: Path, workers: int = 0) -> dict:
    config = train.make_config({"shards": shards, "out": str(out), "epochs": 1, "batch_size": 4, "max_batches": 3,
                                "workers": workers, "seed": 3})
    train.train(config, progress=False)
    return torch.load(out / "last.pt", weights_only=False)["model"]


def _same_weights(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def _stream(shards: str, split: str = "train") -> list:
    """Every sample of a split as the loader yields it (keys and decoded arrays), in order."""
    urls, total = resolve_shards(shards).urls(split)
    loader, _ = make_loader(urls, total, 4, 0, 0, 0, train=False)
    return [(batch["keys"], {k: v for k, v in batch.items() if isinstance(v, torch.Tensor)}) for batch in loader]


def _same_stream(a: list, b: list) -> bool:
    return len(a) == len(b) and all(ka == kb and va.keys() == vb.keys() and all(torch.equal(va[k], vb[k]) for k in va)
                                    for (ka, va), (kb, vb) in zip(a, b))


def test_training_from_a_url_gives_the_weights_of_the_local_path(shards_cvgl, served, tmp_path):
    """One epoch with a DataLoader worker (the opener registered in the worker process too)."""
    assert _same_weights(_train(str(shards_cvgl), tmp_path / "local", 1), _train(served, tmp_path / "url", 1))


def test_the_folder_the_manifest_and_a_file_url_stream_the_local_samples(shards_cvgl, served):
    local = _stream(str(shards_cvgl))
    for spec in (served, served + "manifest.json", Path(shards_cvgl).as_uri()):
        assert _same_stream(local, _stream(spec)), spec


def test_a_brace_pattern_of_shard_urls_streams_the_local_pattern_s_samples(shards_cvgl, served):
    """On main a brace pattern was for local paths only (over HTTP: 'no manifest.json')."""
    names = sorted(p.name for p in Path(shards_cvgl).glob("cvgl-train-*.tar"))
    assert len(names) >= 3, names
    first, last = names[1][len("cvgl-train-"):-4], names[2][len("cvgl-train-"):-4]
    pattern = f"cvgl-train-{{{first}..{last}}}.tar"
    local = _stream(str(Path(shards_cvgl) / pattern))
    assert len(local) and _same_stream(local, _stream(served + pattern))
    assert _same_stream(_stream(str(Path(shards_cvgl) / names[1])), _stream(served + names[1]))   # one shard
    with pytest.raises(ShardError, match=r"1 of the shards it names are not in .*manifest.json \(first: .*999999"):
        resolve_shards(served + f"cvgl-train-{{{first},999999}}.tar")


def test_a_connection_dropped_mid_shard_is_resumed(shards_cvgl, tmp_path):
    server, url = serve(shards_cvgl, drop_once=True)
    try:
        assert _same_stream(_stream(str(shards_cvgl)), _stream(url))
        assert server.RequestHandlerClass.func.dropped   # the server did drop them
    finally:
        server.shutdown()


def test_eval_and_review_from_a_url_give_the_local_predictions_and_views(shards_cvgl, served, tmp_path):
    _train(str(shards_cvgl), tmp_path / "run")
    local = evaluate.predict(tmp_path / "run", str(shards_cvgl), tmp_path / "a", "last", "test", progress=False)
    url = evaluate.predict(tmp_path / "run", served, tmp_path / "b", "last", "test", progress=False)
    pd.testing.assert_frame_equal(pd.read_parquet(local), pd.read_parquet(url))
    views = [review.review(local, shards, tmp_path / name, limit=3, progress=False, mcap=False)
             for name, shards in (("ra", str(shards_cvgl)), ("rb", served))]
    assert views[0]["samples"] == views[1]["samples"] == 3 and not views[1]["skipped"]


def test_verify_over_http_passes_and_catches_a_tampered_shard(shards_cvgl, tmp_path, capsys):
    copy = tmp_path / "shards"
    subprocess.run(["cp", "-r", str(shards_cvgl), str(copy)], check=True)
    server, url = serve(copy)
    try:
        assert verify.main([url]) == 0
        manifest = json.loads((copy / "manifest.json").read_text())
        shard = copy / manifest["splits"]["train"]["shards"][0]["path"]
        data = bytearray(shard.read_bytes())
        data[len(data) // 2] ^= 0xFF   # one byte, the size kept: only the sha256 sees it
        shard.write_bytes(bytes(data))
        capsys.readouterr()
        assert verify.main([url]) == 2
        err = capsys.readouterr().err
        assert f"{url}{shard.name}: field 'splits.train.shards[{shard.name}].sha256'" in err, err
        with pytest.raises(Exception, match="do not match the manifest"):   # the cheap check with --verify
            verify.check_shards(__import__("pipeline.loader").loader.resolve_shards(url), ["train"], full=True)
    finally:
        server.shutdown()


def test_a_server_that_is_gone_is_a_clear_error(tmp_path, monkeypatch, capsys):
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()   # nothing listens there now
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "verify", f"http://127.0.0.1:{port}/"],
                            capture_output=True, text=True, timeout=120, env=env)
    monkeypatch.setattr(remote, "BACKOFF_S", 0.01)   # train in this process: its retries without the waits
    code = cli.main(["train", "--shards", f"http://127.0.0.1:{port}/", "--out", str(tmp_path / "r"), "--quiet"])
    for code, err in ((result.returncode, result.stderr), (code, capsys.readouterr().err)):
        assert code == 2 and "Traceback" not in err, err
        assert f"http://127.0.0.1:{port}/manifest.json" in err and "(after 3 retries)" in err, err


def test_a_missing_backend_names_the_package(monkeypatch):
    import builtins
    real = builtins.__import__
    monkeypatch.setattr(builtins, "__import__",
                        lambda name, *a, **k: (_ for _ in ()).throw(ImportError(f"no {name}")) if name == "fsspec"
                        else real(name, *a, **k))
    with pytest.raises(remote.RemoteError, match=r"s3://bucket/shards/manifest.json: reading s3:// needs fsspec and "
                                                 r"s3fs \(pip install 'stereocal\[remote\]'\)"):
        remote.read_bytes("s3://bucket/shards/manifest.json")


@pytest.mark.slow   # two torchrun trainings on 2 cores: minutes; run by hand (make test-slow)
def test_torchrun_two_ranks_from_a_url_read_what_they_read_locally(shards_cvgl, served, tmp_path):
    """DDP over HTTP: each rank's keys (equal batches, the same shards) and the weights are those of the local
    path's run."""
    runs = {}
    for name, shards in (("local", str(shards_cvgl)), ("url", served)):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
               "pipeline.cli", "train", "--shards", shards, "--out", str(tmp_path / name), "--epochs", "1",
               "--workers", "1", "--record-keys", "--batch-size", "4", "--quiet"]
        result = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, result.stderr[-3000:]
        runs[name] = json.loads((tmp_path / name / "keys.json").read_text())
    assert runs["local"] == runs["url"] and len(runs["url"]["0"]) == len(runs["url"]["1"]) > 0
    weights = [torch.load(tmp_path / n / "last.pt", weights_only=False)["model"] for n in ("local", "url")]
    assert _same_weights(*weights)
