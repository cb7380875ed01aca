"""Runs the native Ceres baseline (benchmarks/ba/ceres_bal) over the shipped BAL problems.

Prints a markdown table (initial and final cost, iterations, termination, best-of-N wall
time of ceres::Solve, /proc/loadavg before and after each configuration) and, with
--traces, writes the per-iteration "iter," lines of selected runs to benchmarks/ba/ceres_traces/.
Build the driver first: `make ceres`. Results: benchmarks/ba/ceres_reference.md.
"""

import argparse
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
BIN = ROOT / "benchmarks" / "ba" / "ceres_bal"
DATA = ROOT / "examples" / "data"
TRACES = ROOT / "benchmarks" / "ba" / "ceres_traces"
FILES = ["problem-49-7776-pre.txt", "bal-ladybug-problem-49-7776-pre-shrink-1800.txt", "dubrovnik-3-7-pre.txt"]
MODES = {"full": [], "fixed": ["--fix-intrinsics", "--fix-first-camera"]}
SOLVERS = ["dense_schur", "iterative_schur", "sparse_schur"]
# (file, mode, solver) whose traces are kept.
TRACED = [
    ("problem-49-7776-pre.txt", "full", "dense_schur"),
    ("problem-49-7776-pre.txt", "full", "iterative_schur"),
    ("bal-ladybug-problem-49-7776-pre-shrink-1800.txt", "full", "dense_schur"),
    ("bal-ladybug-problem-49-7776-pre-shrink-1800.txt", "fixed", "dense_schur"),
]


def loadavg() -> str:
    return " ".join(pathlib.Path("/proc/loadavg").read_text().split()[:3])


def run(args: list[str]) -> tuple[dict[str, str], list[str]]:
    out = subprocess.run([str(BIN), *args], check=True, capture_output=True, text=True).stdout
    fields, trace = {}, []
    for line in out.splitlines():
        if line.startswith("iter,"):
            trace.append(line)
        elif ": " in line and not line.startswith(" "):
            key, value = line.split(": ", 1)
            fields[key] = value
    return fields, trace


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--traces", action="store_true", help="write benchmarks/ba/ceres_traces/*.csv")
    args = parser.parse_args()
    if not BIN.exists():
        sys.exit(f"{BIN} missing: run `make ceres` first")

    print(
        "| file | mode | solver | threads | initial cost | final cost | iterations | termination "
        "| best time (s) | all times (s) | loadavg before -> after |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in FILES:
        for mode, flags in MODES.items():
            for solver in SOLVERS:
                for threads in args.threads:
                    cmd = [str(DATA / name), "--solver", solver, "--threads", str(threads), *flags]
                    before = loadavg()
                    results = [run(cmd)[0] for _ in range(args.repeats)]
                    after = loadavg()
                    times = [float(r["time"].split()[0]) for r in results]
                    r = results[0]
                    assert all(x["final cost"] == r["final cost"] for x in results), results
                    print(
                        f"| {name} | {mode} | {solver} | {threads} | {r['initial cost']} | {r['final cost']} "
                        f"| {r['iterations']} | {r['termination']} | {min(times):.6f} "
                        f"| {' '.join(f'{t:.6f}' for t in times)} | {before} -> {after} |",
                        flush=True,
                    )
    if args.traces:
        TRACES.mkdir(exist_ok=True)
        for name, mode, solver in TRACED:
            fields, trace = run([str(DATA / name), "--solver", solver, *MODES[mode], "--trace"])
            path = TRACES / f"{name.removesuffix('.txt')}-{mode}-{solver}.csv"
            path.write_text("\n".join(trace) + "\n")
            print(f"{path.relative_to(ROOT)}: {len(trace) - 1} rows, final cost {fields['final cost']}")


if __name__ == "__main__":
    main()
