"""Serving throughput and latency, batched vs unbatched, measured side by side in one run.

    python benchmarks/bench_serve.py [--models small|demo] [--clients 16] [--requests 2] [--arrays base64|lists]

Starts the real service twice with `serve run` (serve/config.yaml's deployments, on loopback):
once with the Planner and Actor batching requests (`@serve.batch`, up to --batch (16) per call, 50 ms
wait), once with batches of one. Each time `--clients` threads send `--requests` forecasts each
(K = 8), a bounded load that ends by itself; every request has a timeout. Prints requests per
second, p50 and p99 latency of each, and the batched / unbatched throughput ratio (target >= 2x
at 16 concurrent clients). Service start-up (model loading) is not timed.

Models: `small` (default), random-initialised at the paper's prefix length (bench_planner.py's
small planner: 224 px, 256 image + 256 depth tokens, every plan the full 96 tokens; the tiny
actor), where plan decoding dominates a request as it does at paper scale; `demo`, the tiny
trained models of `make demo` (runs/demo), so small that Serve's own per-request work (HTTP
proxy, handles, JSON) is most of a request on 2 CPU cores and batching gains less.
"""

from __future__ import annotations

import argparse
import base64
import json
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from serve.client import Client  # noqa: E402
from serve.local import LocalService  # noqa: E402


def bodies(demo: Path, n: int) -> list[dict]:
    from empire.data.schema import load_windows

    out = []
    for w in load_windows(demo / "annotated", split="test",
                          columns=["image_jpeg", "intrinsics", "caption", "states", "valid"]):
        hands = {side: {"mano": np.asarray(w["states"][0][h]).tolist()}
                 for h, side in enumerate(("left", "right")) if w["valid"][0][h]}
        out.append({"image": base64.b64encode(w["image_jpeg"]).decode(), "caption": w["caption"],
                    "intrinsics": np.asarray(w["intrinsics"]).tolist(), "hand_state": hands})
        if len(out) == n:
            break
    if not out:
        raise SystemExit(f"no held-out windows under {demo}/annotated: run `make demo` first")
    return out


def small_models(folder: Path) -> tuple[dict, list[bytes]]:
    """Random-initialised bundles at the paper's prefix length and synthetic requests."""
    import cv2
    import torch

    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_planner import SMALL
    from bench_stage2 import synthetic_rows

    from empire.config import config_to_dict, load_config
    from empire.data.synthetic import text_corpus
    from empire.standins.depth import save_tiny_depth_encoder
    from empire.hands.representation import representation
    from empire.standins.mano import write_synthetic_mano
    from empire.models.actor import Actor, save_actor
    from empire.models.planner import Planner
    from empire.models.processor import PlannerProcessor
    from empire.standins.tokenizer import build_plan_tokenizer

    cfg = load_config("tiny", SMALL)
    torch.manual_seed(0)
    tokenizer = build_plan_tokenizer(text_corpus(), cfg.planner.vocab_size)
    planner = Planner.from_config(cfg.planner, tokenizer).eval()
    processor = PlannerProcessor(tokenizer, cfg.planner.image_size, cfg.planner.max_plan_tokens)
    planner.save_pretrained(folder / "planner", processor, {}, config_to_dict(cfg))
    rows = synthetic_rows(cfg, 16)
    rep = representation(cfg.actor.representation)
    statistics = rep.statistics([(np.stack([r["states"] for r in rows]), np.stack([r["valid"] for r in rows]))])
    actor = Actor(cfg.actor, plan_dim=cfg.planner.text_hidden_size)
    save_actor(actor, folder / "actor", statistics)
    write_synthetic_mano(folder / "mano")
    save_tiny_depth_encoder(folder / "depth", cfg.planner.depth_feature_dim, cfg.planner.depth_grid)
    paths = {"planner": folder / "planner", "actor": folder / "actor", "mano_dir": folder / "mano",
             "depth_model": folder / "depth"}
    payloads = []
    for r in rows:
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(r["image_jpeg"][..., ::-1]))
        payloads.append({"image": base64.b64encode(jpeg.tobytes()).decode(), "caption": r["caption"],
                         "fov_deg": [100.0, 70.0],
                         "hand_state": {"left": {"mano": r["states"][0][0].tolist()},
                                        "right": {"mano": r["states"][0][1].tolist()}}})
    return paths, payloads


def demo_models(demo: Path) -> tuple[dict, list[dict]]:
    paths = {"planner": demo / "stage1" / "planner", "actor": demo / "stage2" / "actor", "mano_dir": demo / "mano",
             "depth_model": demo / "depth_encoder"}
    return paths, bodies(demo, 16)


def load(client: Client, payloads: list[bytes], clients: int, per_client: int) -> dict:
    latencies: list[float] = []
    failures: list[str] = []
    lock = threading.Lock()

    def worker(index: int) -> None:
        for j in range(per_client):
            body = payloads[(index * per_client + j) % len(payloads)]
            started = time.perf_counter()
            try:
                status, answer = client.forecast_raw(body)
            except Exception as e:  # noqa: BLE001 - counted, the run goes on
                status, answer = -1, str(e)
            took = time.perf_counter() - started
            with lock:
                (latencies if status == 200 else failures).append(took if status == 200 else f"{status}: {answer}")

    client.forecast_raw(payloads[0])  # warm-up
    threads = [threading.Thread(target=worker, args=(i,)) for i in range(clients)]
    started = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=900)
    elapsed = time.perf_counter() - started
    return {"requests": len(latencies), "failures": failures, "per_s": len(latencies) / elapsed,
            "p50": float(np.percentile(latencies, 50)) if latencies else None,
            "p99": float(np.percentile(latencies, 99)) if latencies else None}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", choices=("small", "demo"), default="small")
    parser.add_argument("--demo", type=Path, default=REPO / "runs" / "demo", help="with --models demo")
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--batch", type=int, default=16, help="max_batch_size of the batched run")
    parser.add_argument("--requests", type=int, default=2, help="requests per client")
    parser.add_argument("--num-samples", type=int, default=8, help="K per request")
    parser.add_argument("--arrays", choices=("base64", "lists"), default="base64",
                        help="the answer's array encoding (docs/SERVING.md)")
    args = parser.parse_args(argv)
    folder = Path(tempfile.mkdtemp(prefix="bench_serve_"))
    paths, requests = small_models(folder) if args.models == "small" else demo_models(args.demo.resolve())
    payloads = [json.dumps({**r, "num_samples": args.num_samples, "arrays": args.arrays}).encode() for r in requests]
    print(f"serving the {args.models} models on loopback: {args.clients} concurrent clients x {args.requests} "
          f"forecasts (K = {args.num_samples}, arrays={args.arrays}) each, {len(payloads)} distinct requests")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, batch, wait_s in ((f"batched ({args.batch} per call, 50 ms wait)", args.batch, 0.05),
                                    ("unbatched (1 per call)", 1, 0.0)):
            batching = {"max_batch_size": batch, "batch_wait_s": wait_s}
            with LocalService({**paths, "planner_deployment": batching, "actor_deployment": batching}, Path(tmp),
                              name=f"batch-{batch}") as client:
                results[name] = load(client, payloads, args.clients, args.requests)
            r = results[name]
            print(f"{name:34s} {r['per_s']:6.2f} requests/s, p50 {r['p50']:.2f} s, p99 {r['p99']:.2f} s, "
                  f"{r['requests']} answered, {len(r['failures'])} failed")
    shutil.rmtree(folder, ignore_errors=True)
    batched, unbatched = results.values()
    print(f"batched / unbatched throughput: {batched['per_s'] / unbatched['per_s']:.2f}x (target >= 2x)")


if __name__ == "__main__":
    main()
