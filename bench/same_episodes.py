"""Do two commits drive the robot alike? `svvla eval` from each, side by side, on the same seeds; rows compared.

Each commit's tree is exported (`git archive`) to a temporary folder and imported through a small package
shim on PYTHONPATH (ahead of the editable install), so both run in this one virtual environment, at the
same time, on the same machine. The rows are matched by (scene, suite, method, seed) and compared on what
the robot did: steps, planner calls, checks, replans, success. A method runs under the name each commit
gives it (`--method NEW=OLD` where the names differ, e.g. `default=sv-gate-correct-tau0.1-confirm0.2`).

    python bench/same_episodes.py --old HEAD~5 --episodes 2 --out runs/same
    python bench/same_episodes.py --old c1b59f3 --new . --method default=sv-gate-correct-tau0.1-confirm0.2

Exit status 0 when every row agrees, 1 when one differs (the table says which and how), 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {  # svvla's subpackages and the source folders they live in (pyproject's package-dir)
    "protocol": "protocol",
    "server": "server",
    "client": "client",
    "sim": "sim_client",
    "train": "train",
    "testing": "testing",
    "evaluation": "evaluation",
}
COMPARED = ("steps", "planner_calls", "verifier_calls", "replans", "success")
DEFAULT_METHODS = "base-k8,sv,sv-no-context,sv-no-image,sv-no-replan,sv-every8"


def export(ref: str, into: Path) -> Path:
    """The tree of `ref` ('.' : this working tree as it is) as a folder; returns it."""
    if ref == ".":
        return ROOT
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def shim(tree: Path, into: Path) -> Path:
    """A folder that makes `import svvla` load `tree`'s sources (links, nothing copied)."""
    pkg = into / "svvla"
    pkg.mkdir(parents=True)
    for item in (tree / "svvla_pkg").iterdir():
        (pkg / item.name).symlink_to(item)
    for name, folder in PACKAGES.items():
        if (tree / folder).is_dir():
            (pkg / name).symlink_to(tree / folder, target_is_directory=True)
    return into


def run_eval(path: Path, out: Path, args: argparse.Namespace, methods: list[str], dynamic: bool) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "svvla.cli",
        "eval",
        "--suites",
        args.suites,
        "--methods",
        ",".join(methods),
        "--episodes",
        str(args.episodes),
        "--first-seed",
        str(args.first_seed),
        "--no-video",
        "--out",
        str(out),
    ] + (["--dynamic"] if dynamic else [])
    env = {**os.environ, "PYTHONPATH": str(path), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    log = open(out.with_suffix(".log"), "w")
    return subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=str(out.parent))


def rows(out: Path, rename: dict[str, str]) -> dict[tuple, dict]:
    found = {}
    for line in (out / "results.jsonl").read_text().splitlines():
        r = json.loads(line)
        method = rename.get(r["method"], r["method"])
        found[(r["scene"], r["suite"], method, r["seed"])] = r
    return found


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--old", required=True, help="a commit (or '.' for the working tree)")
    p.add_argument("--new", default=".", help="a commit, or '.' for the working tree (default)")
    p.add_argument("--methods", default=DEFAULT_METHODS, help="methods both commits name alike, comma-separated")
    p.add_argument(
        "--method",
        action="append",
        default=[],
        metavar="NEW=OLD",
        help="a method the two commits name differently (its name in the new one, then in the old)",
    )
    p.add_argument("--suites", default="spatial,object,goal")
    p.add_argument("--episodes", type=int, default=2, help="seeds per suite and method")
    p.add_argument("--first-seed", type=int, default=20_000, help="selection seeds start at 20000")
    p.add_argument("--static-only", action="store_true", help="static scenes only (default: static and dynamic)")
    p.add_argument("--out", type=Path, required=True, help="folder for both runs' results (rerunning resumes them)")
    args = p.parse_args(argv)
    pairs = [m.partition("=") for m in args.method]
    if any(not sep or not new or not old for new, sep, old in pairs):
        print("same_episodes: --method wants NEW=OLD", file=sys.stderr)
        return 2
    shared = [m for m in args.methods.split(",") if m]
    new_methods = shared + [new for new, _, _ in pairs]
    old_methods = shared + [old for _, _, old in pairs]
    to_new = {old: new for new, _, old in pairs}
    args.out.mkdir(parents=True, exist_ok=True)
    scenes = [False] if args.static_only else [False, True]
    with tempfile.TemporaryDirectory(prefix="svvla-same-") as tmp:
        trees = {
            "old": shim(export(args.old, Path(tmp) / "old-tree"), Path(tmp) / "old"),
            "new": shim(export(args.new, Path(tmp) / "new-tree"), Path(tmp) / "new"),
        }
        for dynamic in scenes:
            scene = "dynamic" if dynamic else "static"
            procs = {
                side: run_eval(
                    trees[side],
                    (args.out / f"{side}-{scene}").resolve(),
                    args,
                    old_methods if side == "old" else new_methods,
                    dynamic,
                )
                for side in ("old", "new")
            }
            print(f"running {scene} scenes: old ({args.old}) and new ({args.new}) side by side ...", flush=True)
            for side, proc in procs.items():
                if proc.wait() != 0:
                    print(f"same_episodes: the {side} run failed; see {args.out / f'{side}-{scene}.log'}")
                    return 2
    old_rows: dict[tuple, dict] = {}
    new_rows: dict[tuple, dict] = {}
    for scene in ["dynamic" if d else "static" for d in scenes]:
        old_rows.update(rows(args.out / f"old-{scene}", to_new))
        new_rows.update(rows(args.out / f"new-{scene}", {}))
    differ = 0
    print(f"\n{'scene':8} {'suite':8} {'method':28} {'seed':>6}  " + "  ".join(f"{c:>15}" for c in COMPARED))
    for key in sorted(set(old_rows) | set(new_rows)):
        old, new = old_rows.get(key), new_rows.get(key)
        if old is None or new is None:
            differ += 1
            print(f"{key}: only in the {'new' if old is None else 'old'} run")
            continue
        cells = []
        for c in COMPARED:
            same = old[c] == new[c]
            cells.append(f"{old[c]!s:>15}" if same else f"{f'{old[c]}->{new[c]}':>15}")
            differ += not same
        mark = "" if all(old[c] == new[c] for c in COMPARED) else "   DIFFERS"
        print(f"{key[0]:8} {key[1]:8} {key[2]:28} {key[3]:>6}  " + "  ".join(cells) + mark)
    same_rows = sum(all(old_rows[k][c] == new_rows[k][c] for c in COMPARED) for k in set(old_rows) & set(new_rows))
    print(f"\n{same_rows} of {len(set(old_rows) | set(new_rows))} episodes identical in {', '.join(COMPARED)}")
    return 0 if differ == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
