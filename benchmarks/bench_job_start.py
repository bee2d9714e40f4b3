"""Two fixed costs of every job's start, with and without their per-machine caches, side by side.

    python benchmarks/bench_job_start.py [--repeats 3]

Each measurement is a fresh process, as a job is, and times the step alone, its imports included:
  - a new local MLflow store and the job's run in it (empire.tracking.mlflow_run): copied from the
    empty template (docs/JOBS.md, "Tracking") vs built by MLflow's schema migrations;
  - the tiny preset's base checkpoint (empire.standins.planner.save_tiny_paligemma): copied from
    the base cache (docs/CHECKPOINTS.md) vs built, which imports transformers' PaliGemma.
"Without" points the cache at a path under a file, so nothing can be read or written there.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

STEPS = {
    "new MLflow store and run": ("EMPIRE_MLFLOW_CACHE", """
import mlflow
from empire.config import load_config
from empire.tracking import mlflow_run
with mlflow_run(load_config("tiny"), OUT, run_name="bench"):
    mlflow.log_metric("x", 1.0)
"""),
    "tiny base checkpoint": ("EMPIRE_BASE_CACHE", """
from empire.config import load_config
from empire.standins.planner import save_tiny_paligemma
save_tiny_paligemma(OUT, load_config("tiny").planner)
"""),
}
TIMED = "import sys, time\nOUT = sys.argv[1]\nt0 = time.perf_counter()\n{code}\nprint(time.perf_counter() - t0)\n"


def timed(code: str, out: Path, env: dict) -> float:
    done = subprocess.run([sys.executable, "-c", TIMED.format(code=code), str(out)], env=env, capture_output=True,
                          text=True, check=True)
    return float(done.stdout.strip().splitlines()[-1])


def main() -> None:
    import os

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp())
    (work / "a_file").touch()
    base = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}
    print(f"seconds of a fresh process's step, best of {args.repeats} (the cache warmed by one run first)")
    for step, (variable, code) in STEPS.items():
        results = {}
        for mode, cache in (("cached", work / f"cache_{variable}"), ("without", work / "a_file" / "cache")):
            env = {**base, variable: str(cache)}
            timed(code, work / f"{variable}_{mode}_warm", env)
            results[mode] = min(timed(code, work / f"{variable}_{mode}_{i}", env) for i in range(args.repeats))
        print(f"  {step}: {results['cached']:.2f} s from the cache vs {results['without']:.2f} s without, "
              f"{results['without'] / results['cached']:.1f}x; {results['without'] - results['cached']:.2f} s saved per job")


if __name__ == "__main__":
    main()
