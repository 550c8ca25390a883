"""Mutation-testing benchmark of the test suite (mutmut 3.10), not a CI step.

Run from the repository root:

    python scripts/mutation.py                      # all modules in MODULE_TESTS
    python scripts/mutation.py alwork/uncertainty/scores.py alwork/eval/metrics.py
    python scripts/mutation.py --survivors alwork/uncertainty/mc.py   # also print each survivor's diff
    python scripts/mutation.py --jobs 2 --equivalent scripts/mutation_equivalent.txt

For each module the working tree (tracked plus untracked-but-not-ignored files) is copied to a
temporary directory, a [tool.mutmut] section is appended to the copy's pyproject.toml that
mutates only that module and runs only the fast test files covering it (slow tests excluded),
and `mutmut run` is started there, so the checkout itself never gets a mutants/ directory.
The result is one Markdown table. Survivors named in the equivalent file (default
scripts/mutation_equivalent.txt, one `mutant-name  reason` per line, `#` comments) are counted
as equivalent, i.e. behaviour-preserving; mutant names depend on the code, so re-check that
list after editing a module. Needs the `test` extra (`pip install -e .[test]`).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_EQUIVALENT = ROOT / "scripts" / "mutation_equivalent.txt"

# Module -> fast test files that exercise it. Only these run against each mutant.
MODULE_TESTS: dict[str, list[str]] = {
    "alwork/uncertainty/mc.py": ["tests/uncertainty/test_mc.py", "tests/model/test_model.py"],
    "alwork/uncertainty/frame_scores.py": ["tests/uncertainty/test_scoring.py"],
    "alwork/uncertainty/scores.py": ["tests/uncertainty/test_uncertainty.py"],
    "alwork/acquire/strategies.py": ["tests/acquire/test_strategies.py"],
    "alwork/acquire/ranking.py": ["tests/acquire/test_strategies.py", "tests/acquire/test_drive_cap.py"],
    "alwork/acquire/candidates.py": ["tests/acquire/test_strategies.py", "tests/acquire/test_candidates.py"],
    "alwork/acquire/baselines.py": ["tests/acquire/test_baselines.py"],
    "alwork/model/losses.py": ["tests/model/test_losses.py", "tests/model/test_model.py"],
    "alwork/eval/metrics.py": ["tests/eval/test_metrics.py", "tests/data/test_eval_labels.py"],
    "alwork/backends/detector.py": ["tests/pool/test_backend.py"],
    "alwork/eval/run.py": ["tests/data/test_eval_labels.py", "tests/eval/test_metrics.py", "tests/pool/test_backend.py"],
}


def working_tree_files() -> list[str]:
    out = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT, check=True, capture_output=True, text=True,
    ).stdout
    # A tracked file deleted in the working tree is still listed by git; skip it.
    return [f for f in out.split("\0") if f and (ROOT / f).is_file()]


def copy_tree(dest: Path) -> None:
    for rel in working_tree_files():
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, target)


def toml_list(items: list[str]) -> str:
    return "[" + ", ".join(f'"{i}"' for i in items) + "]"


def mutmut(workdir: Path, *args: str, quiet: bool = False) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    # The copy lives elsewhere, so the real KITTI frames beside the repository (tests/conftest.py)
    # must be named, or the tests that read them would skip and kill nothing.
    kitti = ROOT.parent / "shared" / "data" / "kitti" / "training"
    if "ALWORK_KITTI_DIR" not in env and kitti.is_dir():
        env["ALWORK_KITTI_DIR"] = str(kitti)
    proc = subprocess.run(
        [sys.executable, "-m", "mutmut", *args], cwd=workdir, env=env, text=True,
        # mutmut's progress goes to stderr so that stdout carries only the table.
        stdout=subprocess.PIPE if quiet else sys.stderr, stderr=subprocess.STDOUT if quiet else None,
    )
    if proc.returncode != 0:
        raise RuntimeError(f"mutmut {' '.join(args)} failed with exit code {proc.returncode} in {workdir}")
    return proc.stdout or ""


def run_module(module: str, jobs: int, keep: bool, show: bool) -> tuple[dict[str, str], dict[str, str]] | None:
    """Mutation-test one module; returns ({mutant: status}, {survivor: diff}), None if untested."""
    tests = [t for t in MODULE_TESTS.get(module, []) if (ROOT / t).is_file()]
    for missing in set(MODULE_TESTS.get(module, [])) - set(tests):
        print(f"note: {missing} does not exist yet, skipped for {module}", file=sys.stderr)
    if not tests:
        print(f"note: no test files for {module}, module skipped (see MODULE_TESTS)", file=sys.stderr)
        return None
    work = Path(tempfile.mkdtemp(prefix="alwork-mutation-"))
    try:
        copy_tree(work)
        with open(work / "pyproject.toml", "a", encoding="utf-8") as f:
            f.write(
                "\n[tool.mutmut]\n"
                f"source_paths = {toml_list([module])}\n"
                f"pytest_add_cli_args_test_selection = {toml_list(tests)}\n"
                'pytest_add_cli_args = ["-m", "not slow", "-p", "no:cacheprovider"]\n'
                'also_copy = ["alwork/"]\n'
            )
        print(f"== {module}: mutmut in {work} on {', '.join(tests)}", file=sys.stderr)
        mutmut(work, "run", "--max-children", str(jobs))
        statuses = {}
        for line in mutmut(work, "results", "--all", "true", quiet=True).splitlines():
            name, sep, status = line.strip().rpartition(": ")
            if sep and "__mutmut_" in name:
                statuses[name] = status
        survivors = [n for n, s in statuses.items() if s == "survived"] if show else []
        diffs = {n: mutmut(work, "show", n, quiet=True) for n in survivors}
        return statuses, diffs
    finally:
        if keep:
            print(f"kept {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


def read_equivalent(path: Path | None) -> dict[str, str]:
    """`mutant-name  reason` per line -> {name: reason}; a missing default file is empty."""
    if path is None or not path.is_file():
        return {}
    equivalent = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, _, reason = line.partition(" ")
            equivalent[name] = reason.strip()
    return equivalent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("modules", nargs="*", default=list(MODULE_TESTS), metavar="MODULE")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="mutmut --max-children")
    parser.add_argument("--equivalent", type=Path, default=DEFAULT_EQUIVALENT,
                        help="file of equivalent survivors, `name reason` per line")
    parser.add_argument("--survivors", action="store_true", help="list mutants neither killed nor survived (timeout, no tests) and print each survivor's diff")
    parser.add_argument("--keep", action="store_true", help="keep the temporary copies")
    args = parser.parse_args()
    equivalent = read_equivalent(args.equivalent)

    rows, survivor_diffs, unkilled = [], {}, {}
    for module in args.modules:
        result = run_module(module.replace(os.sep, "/"), args.jobs, args.keep, args.survivors)
        if result is None:
            continue
        statuses, diffs = result
        counts = Counter(statuses.values())
        equiv = sum(1 for n, s in statuses.items() if s == "survived" and n in equivalent)
        total, killed = len(statuses), counts["killed"]
        other = total - killed - counts["survived"] - counts["timeout"]
        pct = f"{100 * killed / total:.1f}" if total else "-"
        pct_eq = f"{100 * killed / (total - equiv):.1f}" if total > equiv else "-"
        rows.append((module, total, killed, equiv, counts["survived"] - equiv, counts["timeout"], other, pct, pct_eq))
        survivor_diffs.update({n: d for n, d in diffs.items() if n not in equivalent})
        unkilled.update({n: s for n, s in statuses.items() if s not in ("killed", "survived")})

    print("\n| module | mutants | killed | equivalent | survived | timeout | suspicious/other "
          "| kill % | kill % excl. equivalent |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print("| " + " | ".join(str(c) for c in row) + " |")
    if args.survivors:
        for name, status in unkilled.items():
            print(f"- {name}: {status}")
        for name, diff in survivor_diffs.items():
            print(f"\n### {name}\n```diff\n{diff.strip()}\n```")


if __name__ == "__main__":
    main()
