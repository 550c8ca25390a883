"""Disk and simulation CPU of a study's data: the runs of one seed simulating their own
copies, or linking them from the first run's (``alwork.sim.share``).

    python scripts/bench_shared_data.py OUT [--frames LABELED POOL TEST_HIGHWAY TEST_URBAN]

Writes the tiny study's config (``tests/tiny.py``'s ``STUDY``: two rules, random and mi,
here on one seed, without the A/A control and the full-pool reference) to ``OUT``, sets
up each run's data as ``alwork init`` does (``alwork.experiment._simulate``), and prints
the CPU seconds per run and ``du -s --bytes`` of the seed's data root (``du`` counts a
hard-linked file once). Run it with ``PYTHONPATH`` at another checkout to measure that
code: the script uses nothing newer than the study design and ``_simulate``.
"""

from __future__ import annotations

import argparse
import subprocess
import time
from pathlib import Path

import alwork
from alwork.experiment import _simulate
from alwork.study.design import load_study, plan_runs

CONFIG = """seed = 0
[study]
name = "tiny"
strategies = ["random", "mi"]
seeds = [0]
rounds = 2
random_rounds = 3
aa_control = false
full_reference = false
workers = 1
out = "{out}/reports"
[grid]
x_range = [0.0, 16.0]
y_range = [-8.0, 8.0]
[data]
root = "{out}/data"
labeled_highway = {labeled}
pool_urban = {pool}
test_highway = {test_highway}
test_urban = {test_urban}
[al]
batch_frames = 2
epochs = 1
min_steps = 2
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="a new folder")
    parser.add_argument("--frames", type=int, nargs=4, default=[3, 6, 2, 2],
                        metavar=("LABELED", "POOL", "TEST_HIGHWAY", "TEST_URBAN"))
    args = parser.parse_args()
    args.out.mkdir(parents=True)
    labeled, pool, test_highway, test_urban = args.frames
    cfg = args.out / "study.toml"
    cfg.write_text(CONFIG.format(out=args.out.resolve(), labeled=labeled, pool=pool,
                                 test_highway=test_highway, test_urban=test_urban))
    study, base = load_study(cfg)
    runs = plan_runs(study, base)
    cpu = []
    for run in runs:
        start = time.process_time()
        _simulate(run.settings, run.name)
        cpu.append(time.process_time() - start)
    roots = sorted({run.settings.data.root for run in runs})
    du = subprocess.run(["du", "-s", "--bytes", *roots], capture_output=True, text=True, check=True)
    print(f"alwork at {Path(alwork.__file__).parent}: {len(runs)} runs of {sum(args.frames)} frames "
          f"({', '.join(r.name for r in runs)})")
    print(f"CPU s: {sum(cpu):.2f} (per run: {' + '.join(f'{c:.2f}' for c in cpu)})")
    print(f"du -s --bytes: {du.stdout.strip()}")


if __name__ == "__main__":
    main()
