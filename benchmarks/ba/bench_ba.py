"""Bundle adjustment: torch_imgeom.ba vs native Ceres 2.1 (and peers), side by side in one run.

    python benchmarks/ba/bench_ba.py [--repeats 3] [--growth | --no-growth] [--max-growth-points N]

1. Shipped BAL problems (examples/data), every mode and solver, 1 and 2 threads: native Ceres
   (``benchmarks/ba/ceres_bal``, built by ``make ceres``) and this project, interleaved run by run,
   best of ``--repeats``; the final costs must agree (they are printed), the ratio is
   Ceres time / our time (> 1: we are faster). Both times are of the solve alone: Ceres's
   ``ceres::Solve`` wall time and our ``result.time`` (problem in memory to result). Both warm:
   where a solve is short, each side solves it again and again for about ``WARM_SECONDS``
   (Ceres in its own process, ``ceres_bal --repeat K``; ours back to back) and keeps its fastest.
   A millisecond solve measured once is mostly a cold core: Ceres's came right after it loaded
   the file, ours right after Ceres's process.
2. Peers, where they run (``benchmarks/peers/peers_ba.py``: COLMAP's cost functions on Ceres through
   pycolmap/pyceres, theseus), on the same problems.
3. Growth: synthetic problems with known truth (``torch_imgeom.ba.synthetic_problem``) from 50
   cameras x 10k points to 2,000 cameras x 500k points, ``iterative_schur``, 5 iterations, 1
   thread: time of the solve, time per PCG iteration and peak resident memory of each process
   (``/usr/bin/time``),
   written as ``benchmarks/ba/results_ba_growth.png``.

Writes ``benchmarks/ba/results_ba.md``. Absolute times on a shared 2-core machine are noise;
the ratios of runs interleaved in one session are what to read.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import platform
import re
import subprocess
import sys
import tempfile

import torch

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parents[1]
DATA = ROOT / "examples" / "data"
CERES = HERE / "ceres_bal"
FILES = {
    "problem-49-7776-pre": ("problem-49-7776-pre.txt", ["full", "fixed"]),
    "shrink-1800": ("bal-ladybug-problem-49-7776-pre-shrink-1800.txt", ["full", "fixed"]),
    # full is underdetermined (48 parameters, 38 residuals): we refuse it, so only "fixed" is timed
    "dubrovnik-3-7": ("dubrovnik-3-7-pre.txt", ["fixed"]),
}
SOLVERS = ["dense_schur", "iterative_schur"]
# Small synthetic problems (cameras, points), where a solve is milliseconds and the time between
# kernels shows (the 5-20 cameras)
SMALL = [(5, 200), (10, 400), (20, 800)]
GROWTH = [(50, 10_000), (100, 25_000), (200, 50_000), (500, 100_000), (1000, 250_000), (2000, 500_000)]
GROWTH_ITERATIONS = 5
# A short solve is timed warm: K solves in a row on each side, K = WARM_SECONDS / (one solve), at
# most MAX_WARM_SOLVES; a solve of WARM_SECONDS or more runs once per repeat.
WARM_SECONDS = 0.2
MAX_WARM_SOLVES = 50


# --- one run of each side ----------------------------------------------------------------------


def run_ceres(
    path: pathlib.Path, mode: str, solver: str, threads: int, max_iterations: int = 50, solves: int = 1
) -> dict:
    """Native Ceres: its printed costs, iterations and time (the fastest of ``solves`` in one process,
    each from the file's start), and its peak RSS."""
    args = [
        str(CERES),
        str(path),
        "--solver",
        solver,
        "--threads",
        str(threads),
        "--max-iterations",
        str(max_iterations),
        "--trace",
        "--repeat",
        str(solves),
    ]
    if mode == "fixed":
        args += ["--fix-intrinsics", "--fix-first-camera"]
    out = _timed(args)
    fields = dict(
        re.findall(r"^(initial cost|final cost|time|iterations|last_iteration): ([^\s]+)", out["stdout"], re.M)
    )
    return {
        "initial_cost": float(fields["initial cost"]),
        "final_cost": float(fields["final cost"]),
        "time": float(fields["time"]),
        "steps": int(fields["last_iteration"]),
        "iterations": int(fields["iterations"]),
        # column 9 of the trace lines: linear_solver_iterations (0 at iteration 0)
        "linear_iterations": sum(int(line.split(",")[8]) for line in re.findall(r"^iter,\d.*$", out["stdout"], re.M)),
        "peak_rss_mb": out["peak_rss_mb"],
    }


def run_ours(problem: object, mode: str, solver: str, threads: int, max_iterations: int = 50, solves: int = 1) -> dict:
    """Our solve, ``solves`` times in a row: the fastest."""
    from torch_imgeom.ba import bundle_adjust_bal

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        result = min(
            (
                bundle_adjust_bal(
                    problem,
                    solver=solver,
                    fix_intrinsics=mode == "fixed",
                    fixed_cameras=[0] if mode == "fixed" else None,
                    max_iterations=max_iterations,
                )
                for _ in range(solves)
            ),
            key=lambda r: r.time,
        )
    finally:
        torch.set_num_threads(before)
    return {
        "initial_cost": result.initial_cost,
        "final_cost": result.final_cost,
        "time": result.time,
        "steps": result.history[-1].iteration,
        "iterations": result.iterations,
        "linear_iterations": sum(h.linear_solver_iterations for h in result.history),
        "status": result.status_name,
    }


def _timed(args: list[str]) -> dict:
    """Run ``args`` under /usr/bin/time -f %M: stdout and the peak resident set in MB."""
    with tempfile.NamedTemporaryFile("r", suffix=".rss") as rss:
        done = subprocess.run(["/usr/bin/time", "-f", "%M", "-o", rss.name, *args], capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{args[0]} failed ({done.returncode}): {done.stderr[-2000:]}")
        return {"stdout": done.stdout, "peak_rss_mb": int(rss.read().split()[-1]) / 1024}


# --- 1. shipped problems ---------------------------------------------------------------------


def compare(name: str, path: pathlib.Path, problem: object, modes: list[str], repeats: int) -> list[dict]:
    """Ceres and ours on one problem, every mode, solver and thread count, interleaved run by run."""
    rows = []
    for mode in modes:
        for solver in SOLVERS:
            for threads in (1, 2):
                # how many solves in a row make a warm time; a long solve runs once, and this first
                # run is then its first repeat
                first = run_ceres(path, mode, solver, threads)
                solves = max(1, min(MAX_WARM_SOLVES, int(WARM_SECONDS / max(first["time"], 1e-6))))
                ceres, ours = [], []
                for k in range(repeats):  # interleaved: both see the same machine load
                    run = first if k == 0 and solves == 1 else run_ceres(path, mode, solver, threads, solves=solves)
                    ceres.append({**run, "solves": solves})
                    ours.append({**run_ours(problem, mode, solver, threads, solves=solves), "solves": solves})
                c = min(ceres, key=lambda r: r["time"])
                o = min(ours, key=lambda r: r["time"])
                rows.append(
                    {"problem": name, "mode": mode, "solver": solver, "threads": threads, "ceres": c, "ours": o}
                )
                print(
                    f"{name:20s} {mode:5s} {solver:15s} {threads}t  ceres {1e3 * c['time']:9.2f} ms "
                    f"({c['final_cost']:.9e}, {c['iterations']})  ours {1e3 * o['time']:9.2f} ms "
                    f"({o['final_cost']:.9e}, {o['iterations']})  ceres/ours {c['time'] / o['time']:5.2f}",
                    flush=True,
                )
    return rows


def shipped(repeats: int) -> list[dict]:
    """The shipped BAL problems, then the small synthetic ones (written as BAL files for Ceres)."""
    from torch_imgeom.ba import synthetic_problem, write_bal
    from torch_imgeom.bal import load_bal

    rows = []
    for name, (file, modes) in FILES.items():
        rows += compare(name, DATA / file, load_bal(DATA / file), modes, repeats)
    with tempfile.TemporaryDirectory() as tmp:
        for cameras, points in SMALL:
            problem, _ = synthetic_problem(cameras, points, seed=0)
            path = pathlib.Path(tmp) / f"synthetic-{cameras}-{points}.txt"
            write_bal(problem, path)
            rows += compare(f"synthetic {cameras} x {points}", path, problem, ["full", "fixed"], repeats)
    return rows


# --- 2. peers ----------------------------------------------------------------------------------


def peers() -> list[dict]:
    try:
        sys.path.insert(0, str(HERE.parent / "peers"))
        import peers_ba
    except ImportError as error:
        print(f"peers: benchmarks/peers/peers_ba.py not importable ({error})")
        return []
    rows = []
    for peer, runner in peers_ba.RUNNERS.items():
        for name, (file, modes) in FILES.items():
            if name == "dubrovnik-3-7":
                continue
            for mode in modes:
                fixed = mode == "fixed"
                try:
                    out = runner(str(DATA / file), fix_intrinsics=fixed, fix_first_camera=fixed, threads=1)
                except Exception as error:  # a peer that fails is reported, not fatal
                    out = {"name": peer, "error": f"{type(error).__name__}: {str(error)[:300]}"}
                if out is None:
                    reason = peers_ba.UNAVAILABLE.get(peer, "not importable")
                    rows.append({"problem": "all", "mode": "", "name": peer, "error": f"unavailable ({reason})"})
                    print(f"peer {peer}: unavailable ({reason})", flush=True)
                    break
                out.update(problem=name, mode=mode)
                rows.append(out)
                print(f"peer {name} {mode}: {out.get('name')} {out.get('final_cost')} {out.get('time')}", flush=True)
            else:
                continue
            break
    return rows


# --- 3. growth ---------------------------------------------------------------------------------


def growth(max_points: int) -> list[dict]:
    from torch_imgeom.ba import synthetic_problem, write_bal

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for cameras, points in GROWTH:
            if points > max_points:
                continue
            problem, _ = synthetic_problem(num_cameras=cameras, num_points=points, seed=0)
            path = pathlib.Path(tmp) / f"synthetic-{cameras}-{points}.txt"
            write_bal(problem, path)
            del problem
            # The PCG iterations per LM step grow along the solve (2, 7, 15, 37, 76 at 1,000
            # cameras) and the two sides need not take the same number, so the unit of work is one
            # PCG iteration: (time of GROWTH_ITERATIONS iterations - time of 1) / (PCG iterations
            # between), which cancels setup (Ceres's preprocessing, our structure, first calls).
            ceres = [run_ceres(path, "fixed", "iterative_schur", 1, n) for n in (1, GROWTH_ITERATIONS)]
            ours = []
            for n in (1, GROWTH_ITERATIONS):
                out = _timed([sys.executable, __file__, "--one", str(path), "--max-iterations", str(n)])
                ours.append({**json.loads(out["stdout"].strip().splitlines()[-1]), "peak_rss_mb": out["peak_rss_mb"]})
            row = {"cameras": cameras, "points": points, "observations": ours[1]["observations"]}
            for side, (short, long) in (("ceres", ceres), ("ours", ours)):
                pcg = long["linear_iterations"] - short["linear_iterations"]
                row[side] = {**long, "per_linear_iteration": (long["time"] - short["time"]) / max(pcg, 1)}
            rows.append(row)
            c, o = row["ceres"], row["ours"]
            print(
                f"growth {cameras:5d} cameras {points:7d} points {row['observations']:8d} obs: "
                f"ceres {c['time']:.3f} s ({c['linear_iterations']} PCG), "
                f"{1e3 * c['per_linear_iteration']:.2f} ms/PCG, {c['peak_rss_mb']:.0f} MB; "
                f"ours {o['time']:.3f} s ({o['linear_iterations']} PCG), "
                f"{1e3 * o['per_linear_iteration']:.2f} ms/PCG, {o['peak_rss_mb']:.0f} MB "
                f"(after import+load {o['loaded_rss_mb']:.0f} MB)",
                flush=True,
            )
            path.unlink()
    return rows


def one(path: str, max_iterations: int) -> None:
    """``--one``: our solve of one file (fixed mode, iterative, 1 thread) as one JSON line."""
    import resource

    from torch_imgeom.bal import load_bal

    problem = load_bal(path)
    loaded = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    out = run_ours(problem, "fixed", "iterative_schur", 1, max_iterations)
    out.update(loaded_rss_mb=loaded, observations=problem.num_observations)
    print(json.dumps(out))


def plot_growth(rows: list[dict], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    obs = [r["observations"] for r in rows]
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(16, 4.5))
    for side, label in (("ceres", "native Ceres 2.1"), ("ours", "torch_imgeom.ba")):
        ax0.plot(obs, [r[side]["time"] for r in rows], "o-", label=label)
        ax1.plot(obs, [1e3 * r[side]["per_linear_iteration"] for r in rows], "o-", label=label)
        ax2.plot(obs, [r[side]["peak_rss_mb"] for r in rows], "o-", label=label)
    ax2.plot(
        obs,
        [r["ours"]["loaded_rss_mb"] for r in rows],
        "--",
        color="gray",
        label="ours: torch + problem, before solving",
    )
    for ax, ylabel in (
        (ax0, f"seconds, solve of {GROWTH_ITERATIONS} LM iterations"),
        (ax1, "ms per PCG iteration"),
        (ax2, "peak resident memory (MB)"),
    ):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("observations (cameras 50 to 2,000, points 10k to 500k)")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle("bundle adjustment growth: iterative_schur, 1 thread, camera 0 and intrinsics fixed")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


# --- report ----------------------------------------------------------------------------------


def _scaling_table(shipped_rows: list[dict]) -> list[str]:
    """1 thread's time over 2 threads' for each side, where both were measured (the issue's target:
    >= 1.7x on Ladybug full; docs/bundle_adjustment.md says where it stops)."""
    by = {(r["problem"], r["mode"], r["solver"], r["threads"]): r for r in shipped_rows}
    lines = [
        "### 2 threads against 1 (1-thread time / 2-thread time, same run)",
        "",
        "| problem | mode | solver | Ceres | ours |",
        "|---|---|---|---|---|",
    ]
    for (problem, mode, solver, threads), one in by.items():
        two = by.get((problem, mode, solver, 2))
        if threads != 1 or two is None:
            continue
        ceres, ours = (one[side]["time"] / two[side]["time"] for side in ("ceres", "ours"))
        lines.append(f"| {problem} | {mode} | {solver} | {ceres:.2f} | {ours:.2f} |")
    return [*lines, ""] if len(lines) > 4 else []


def _stamp() -> str:
    """This run's date and commit, which each section of the JSON records."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=HERE, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "an unknown commit"
    return f"{datetime.date.today()} at {commit}"


def _measured(section: str, dates: dict[str, str], now: str) -> list[str]:
    """The line that says when a section was measured, unless ``now`` (this run's ``_stamp``):
    a section kept by --reuse is older."""
    when = dates.get(section)
    if when == now:
        return []
    return [f"Kept from an earlier run (`--reuse`): measured {when or 'at a date and commit not recorded'}.", ""]


def report(
    shipped_rows: list[dict], peer_rows: list[dict], growth_rows: list[dict], dates: dict[str, str], now: str
) -> str:
    lines = [
        "# Bundle adjustment: torch_imgeom.ba vs native Ceres",
        "",
        f"Generated by `benchmarks/ba/bench_ba.py` ({datetime.date.today()}; "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores; torch {torch.__version__}). "
        "Times: best of the repeats, the two sides interleaved "
        "run by run; `ceres/ours` > 1 means torch_imgeom is faster. Both times are the solve alone, warm: "
        f"a solve shorter than {WARM_SECONDS} s is run K times in a row on each side (Ceres in its own process, "
        "`ceres_bal --repeat K`), K given in the table, and the fastest kept.",
        "",
    ]
    if shipped_rows:
        lines += [
            "## Shipped BAL problems, and small synthetic ones",
            "",
            *_measured("shipped", dates, now),
            "`synthetic C x N`: `synthetic_problem(C, N, seed=0)`, written as a BAL file for Ceres.",
            "",
            "| problem | mode | solver | threads | Ceres final (iterations) | ours final (iterations) "
            "| K | Ceres ms | ours ms | ceres/ours |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in shipped_rows:
            c, o = r["ceres"], r["ours"]
            lines.append(
                f"| {r['problem']} | {r['mode']} | {r['solver']} | {r['threads']} "
                f"| {c['final_cost']:.9e} ({c['iterations']}) | {o['final_cost']:.9e} ({o['iterations']}) "
                f"| {c.get('solves', 1)} | {1e3 * c['time']:.2f} | {1e3 * o['time']:.2f} "
                f"| {c['time'] / o['time']:.2f} |"
            )
        lines += ["", *_scaling_table(shipped_rows)]
    if peer_rows:
        lines += [
            "## Peers (1 thread)",
            "",
            *_measured("peers", dates, now),
            "| problem | mode | peer | initial | final | iterations | s | note |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in peer_rows:
            if "error" in r:
                lines.append(f"| {r['problem']} | {r['mode']} | {r['name']} | | | | | did not run: {r['error']} |")
            else:
                lines.append(
                    f"| {r['problem']} | {r['mode']} | {r['name']} | {r['initial_cost']:.9e} | {r['final_cost']:.9e} "
                    f"| {r['iterations']} | {r['time']:.3f} | {r.get('note', '')} |"
                )
        lines.append("")
    if growth_rows:
        lines += [
            "## Growth",
            "",
            *_measured("growth", dates, now),
            f"Synthetic problems (`synthetic_problem(C, N, seed=0)`, 2 to 6 views per point), `iterative_schur`, "
            f"1 thread, camera 0 and intrinsics fixed, each side in its own process. 'solve s': the solve of "
            f"{GROWTH_ITERATIONS} LM iterations (PCG iterations in brackets: they grow along the solve, and the "
            "two sides need not take the same number). 'ms/PCG': (solve of "
            f"{GROWTH_ITERATIONS} iterations - solve of 1) / the PCG iterations between, the cost of the unit "
            "of work with setup cancelled. "
            f"Peak RSS of the {GROWTH_ITERATIONS}-iteration process (`/usr/bin/time -f %M`); ours includes the "
            "torch runtime and the problem as loaded, shown alone as 'ours before solving'.",
            "",
            "![growth](results_ba_growth.png)",
            "",
            "| cameras | points | observations | Ceres solve s (PCG) | ours solve s (PCG) | ceres/ours "
            "| Ceres ms/PCG | ours ms/PCG | ceres/ours | Ceres MB | ours MB | ours before solving MB |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in growth_rows:
            c, o = r["ceres"], r["ours"]
            pc, po = 1e3 * c["per_linear_iteration"], 1e3 * o["per_linear_iteration"]
            lines.append(
                f"| {r['cameras']} | {r['points']} | {r['observations']} "
                f"| {c['time']:.3f} ({c['linear_iterations']}) | {o['time']:.3f} ({o['linear_iterations']}) "
                f"| {c['time'] / o['time']:.2f} | {pc:.2f} | {po:.2f} | {pc / po:.2f} "
                f"| {c['peak_rss_mb']:.0f} | {o['peak_rss_mb']:.0f} | {o['loaded_rss_mb']:.0f} |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--shipped", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--growth", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--peers", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--quick", action="store_true", help="the shipped problems only (--no-growth --no-peers)")
    parser.add_argument("--max-growth-points", type=int, default=500_000)
    parser.add_argument("--one", metavar="FILE", help=argparse.SUPPRESS)
    parser.add_argument("--max-iterations", type=int, default=GROWTH_ITERATIONS, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=str(HERE / "results_ba.md"))
    parser.add_argument("--json", metavar="FILE", help="also write every measurement as JSON")
    parser.add_argument(
        "--reuse", metavar="FILE", help="a --json file of an earlier run: the sections turned off come from it"
    )
    args = parser.parse_args()
    if args.quick:
        args.growth = args.peers = False
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if args.one:
        one(args.one, args.max_iterations)
        return 0
    if not CERES.exists():
        print(f"{CERES} is missing: run `make ceres` (builds native Ceres's driver)", file=sys.stderr)
        return 1
    import torch_imgeom

    if not torch_imgeom.has_cpp_extension():
        print(f"the C++ extension is not loaded: {torch_imgeom.cpp_extension_error()}", file=sys.stderr)
        return 1
    kept = json.loads(pathlib.Path(args.reuse).read_text()) if args.reuse else {}
    shipped_rows = shipped(args.repeats) if args.shipped else kept.get("shipped", [])
    peer_rows = peers() if args.peers else kept.get("peers", [])
    growth_rows = growth(args.max_growth_points) if args.growth else kept.get("growth", [])
    if growth_rows and args.growth:
        plot_growth(growth_rows, pathlib.Path(args.out).parent / "results_ba_growth.png")
    today, kept_dates = _stamp(), kept.get("dates", {})
    dates = {
        name: today if ran else kept_dates.get(name, "")
        for name, ran in (("shipped", args.shipped), ("peers", args.peers), ("growth", args.growth))
    }
    pathlib.Path(args.out).write_text(report(shipped_rows, peer_rows, growth_rows, dates, today))
    if args.json:
        pathlib.Path(args.json).write_text(
            json.dumps({"shipped": shipped_rows, "peers": peer_rows, "growth": growth_rows, "dates": dates})
        )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
