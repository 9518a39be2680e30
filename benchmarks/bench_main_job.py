"""The main job's pool judged as a user of `make run` meets it (issue 9, "The bar").

`make run` pre-merges the default pool on first start (`service.bootstrap`); `immp demo`
then uploads a THÖR run, a site no source of that pool holds, and merges for it. This
does the same through a fresh `immp serve`: the pool (built here with the quickstart's
own `build_default_pool`, or taken from `--pool DIR`) is pushed over `POST /checkpoints`,
the demo's THÖR run is uploaded over `POST /datasets`, and one `POST /merge-jobs` with
the API defaults follows. Printed: the job's val and test figures for the merged planner,
the merge before its fine-tune, constant velocity and the pool's best member on val.

    .venv/bin/python benchmarks/bench_main_job.py --pool-out DIR   # build, keep, judge
    .venv/bin/python benchmarks/bench_main_job.py --pool DIR       # a pool built before
    .venv/bin/python benchmarks/bench_main_job.py --pool DIR --no-refit  # finetune_refit: false
    .venv/bin/python benchmarks/bench_main_job.py --pool DIR --param finetune_blend=0.5
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from bench_new_site import add_job_parameters, job_parameters, report
from served import served

from service.bootstrap import build_default_pool
from service.demo import THOR_FPS, THOR_RUN, thor_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pool", type=Path, help="a pool directory to push (no build)")
    parser.add_argument(
        "--pool-out", type=Path, help="build the default pool here and keep it (default: temp)"
    )
    add_job_parameters(parser)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        pool_dir = args.pool
        if pool_dir is None:
            pool_dir = args.pool_out or Path(tmp) / "pool"
            start = time.perf_counter()
            build_default_pool(pool_dir)
            print(f"default pool built in {time.perf_counter() - start:.0f} s")
        with served(Path(tmp) / "immp") as zoo:
            pushed = zoo.push_pool(pool_dir)
            members = [c for c in zoo.checkpoints() if c["selection"] not in ("init", "merged")]
            architecture = members[0]["architecture"]
            domains = sorted({c["domain"] for c in members})
            print(f"pushed {len(pushed)} files: '{architecture}' from {', '.join(domains)}")
            dataset = zoo.upload_dataset(thor_table(), name="thor1-demo", fps=THOR_FPS)
            print(f"uploaded THÖR {THOR_RUN.name}: windows per split {dataset['splits']}")
            body = {
                "architecture": architecture,
                "target_dataset_id": dataset["id"],
                "pool_filter": {"domains": domains},
                **job_parameters(args),
            }
            start = time.perf_counter()
            job = zoo.watch_job(zoo.submit_job(**body)["id"])
            print(f"job with the API defaults in {time.perf_counter() - start:.0f} s")
            report(job["metrics"])


if __name__ == "__main__":
    main()
