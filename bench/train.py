"""Benchmark of training and the streaming loader, printed as JSON. Run by hand, not as a test:

    .venv/bin/python bench/train.py                      # renders 960 pairs at 150 px first
    .venv/bin/python bench/train.py --shards SHARDS      # or uses existing shards
    .venv/bin/python bench/train.py --paper              # the paper's setting (Inception-v3; a GPU and torchvision)

Figures:
- train_samples_per_s and data_wait_fraction: the second of two epochs of manifests/train-cpu-bench.toml
  (small backbone at the shards' size), from the run's metrics;
- loader_samples_per_s (workers 0 and 2) beside decode_bound_samples_per_s: reading the same tars with tarfile
  and decoding both PNGs and calib.json in one loop, no pipeline;
- loader_peak_rss_mib for 1x and 10x the shards (a manifest listing every shard ten times), each in a fresh
  process with workers 0: flat when nothing accumulates;
- the same training and loader figures with --shards the URL of the shards served over HTTP on 127.0.0.1
  (http.server in a thread; pipeline/remote.py streams them), in the same run: *_url.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import resource
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import ingest, train  # noqa: E402
from pipeline.loader import make_loader, resolve_shards  # noqa: E402
from pipeline.synth.cli import synth_cvgl  # noqa: E402


def decode_bound(urls: list[str]) -> float:
    start, n = time.perf_counter(), 0
    for url in urls:
        with tarfile.open(url) as tar:
            for member in tar:
                data = tar.extractfile(member).read()
                if member.name.endswith(".png"):
                    cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
                elif member.name.endswith("calib.json"):
                    json.loads(data)
                    n += 1
    return n / (time.perf_counter() - start)


def loader_rate(urls: list[str], total: int, workers: int) -> float:
    loader, _ = make_loader(urls, total, 32, workers, 0, 0, train=False)
    start, n = time.perf_counter(), 0
    for batch in loader:
        n += len(batch["keys"])
    return n / (time.perf_counter() - start)


def loader_rss(manifest: Path) -> float:
    """Peak RSS (MiB, VmHWM: ru_maxrss of a child started from a large parent reports the parent's) of a fresh
    process that streams every train shard of the manifest once."""
    code = ("import resource, sys; sys.path.insert(0, %r)\n"
            "from pipeline.loader import make_loader, resolve_shards\n"
            "s = resolve_shards(%r); urls, n = s.urls('train')\n"
            "loader, _ = make_loader(urls, n, 32, 0, 0, 0, train=False)\n"
            "count = sum(len(b['keys']) for b in loader)\n"
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]\n"
            "print(count, int(hwm) / 1024)") % (str(ROOT), str(manifest))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    return round(float(out[1]), 1), int(out[0])


def serve(folder: Path) -> tuple[http.server.ThreadingHTTPServer, str]:
    """A static HTTP server of folder on 127.0.0.1 in a thread, and its URL."""
    handler = type("Quiet", (http.server.SimpleHTTPRequestHandler,), {"log_message": lambda *a: None})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=str(folder)))
    server.handle_error = lambda *args: None   # a client that read a shard's first header and left, not an error
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}/"


def train_rates(config: dict, shards: str, out: Path) -> tuple[dict, float]:
    """The second epoch's metrics row of a training from `shards`, and the training's wall time."""
    start = time.perf_counter()
    train.train(train.make_config({**config, "shards": shards, "out": str(out)}), progress=False)
    return train.read_metrics(out)[-1], time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shards", type=Path, help="existing shards (default: render and ingest a fresh set)")
    parser.add_argument("--pairs", type=int, default=960, help="pairs to render when --shards is not given")
    parser.add_argument("--paper", action="store_true", help="use manifests/train-paper-gpu.toml (Inception-v3)")
    parser.add_argument("--batches", type=int, default=20, help="training batches per epoch (default 20)")
    parser.add_argument("--fusion", choices=("late", "parallax"), help="override the recipe's fusion (default late)")
    args = parser.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="stereocal-bench-train-"))
    shards = args.shards
    if shards is None:
        synth_cvgl(work / "raw", args.pairs // 2, 2, 150, seed=0, workers=2, progress=False)
        shards = work / "shards"
        ingest.ingest("cvgl", work / "raw", shards, ingest.make_config({"shard_size": 64, "workers": 2}),
                      progress=False)
    recipe = "train-paper-gpu.toml" if args.paper else "train-cpu-bench.toml"
    config = tomllib.loads((ROOT / "manifests" / recipe).read_text())["train"]
    config.update({"shards": str(shards), "out": str(work / "run"), "epochs": 2, "max_batches": args.batches,
                   "val_split": ""})
    if args.fusion:
        config["fusion"] = args.fusion
    last, wall = train_rates(config, str(shards), work / "run")
    server, url = serve(shards)
    last_url, wall_url = train_rates(config, url, work / "run-url")
    urls_http, total_http = resolve_shards(url).urls("train")
    s = resolve_shards(str(shards))
    urls, total = s.urls("train")
    manifest = json.loads((shards / "manifest.json").read_text())
    for split in manifest["splits"].values():
        split["shards"] = [dict(sh, path=str((shards / sh["path"]).resolve())) for sh in split["shards"]] * 10
    ten = work / "manifest-10x.json"
    ten.write_text(json.dumps(manifest))
    rss1, n1 = loader_rss(shards / "manifest.json")
    rss10, n10 = loader_rss(ten)
    bound = decode_bound(urls)
    rate0, rate2 = loader_rate(urls, total, 0), loader_rate(urls, total, 2)
    http0, http2 = loader_rate(urls_http, total_http, 0), loader_rate(urls_http, total_http, 2)
    server.shutdown()
    report = {
        "recipe": recipe, "backbone": config.get("backbone"), "fusion": config.get("fusion", "late"),
        "image_size": manifest["config"]["size"],
        "batch_size": config.get("batch_size"), "device": "cuda" if __import__("torch").cuda.is_available() else "cpu",
        "train_samples_per_s": round(last["samples_per_s"], 1),
        "data_wait_fraction": round(last["data_wait_fraction"], 4),
        "train_wall_s": round(wall, 1),
        "train_samples_per_s_url": round(last_url["samples_per_s"], 1),
        "data_wait_fraction_url": round(last_url["data_wait_fraction"], 4), "train_wall_s_url": round(wall_url, 1),
        "loader_samples_per_s_workers0_url": round(http0, 1), "loader_samples_per_s_workers2_url": round(http2, 1),
        "loader_samples_per_s_workers0": round(rate0, 1), "loader_samples_per_s_workers2": round(rate2, 1),
        "decode_bound_samples_per_s": round(bound, 1), "loader_over_bound_workers0": round(rate0 / bound, 3),
        "loader_peak_rss_mib_1x": rss1, "loader_peak_rss_mib_10x": rss10, "samples_1x": n1, "samples_10x": n10,
        "rss_10x_over_1x": round(rss10 / rss1, 3),
        "bench_peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
