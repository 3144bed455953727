"""`svvla checkpoints pack|verify`: the shipped default models and their manifest.

`pack` copies an exported planner and verifier (and, optionally, the paper's ablation verifiers,
as `verifier-no-context/` and `verifier-no-image/`) into `checkpoints/` and writes `manifest.json` from
their own training records (command, seed, data paths and content hash, validation losses), each
dataset's collection settings (for DAgger data, the policy that drove), the sha256 of every file,
and the evaluation reports given with `--report NAME=FILE` (success rates and calls, each with the
command that produced it). `verify` recomputes every hash and checks each model loads and that its
training record is the one the manifest states: what the tests run.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
SIZE_LIMIT = 30 * 1024 * 1024  # what may be committed, all files together


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _record(folder: Path, meta_file: str) -> dict[str, Any]:
    meta = json.loads((folder / meta_file).read_text())
    training = dict(meta.get("training") or {})
    training.pop("history", None)  # the full loss curve stays in the checkpoint's own file
    return training


def evaluation_record(folder: Path) -> dict[str, Any]:
    """What an `svvla eval` folder measured: per scene, suite and method the episodes, success with
    its 95% interval and the calls per episode, with the commands that ran them."""
    from svvla.evaluation.tables import by_scene, load_results, summarize

    rows = load_results(folder / "results.jsonl")
    if not rows:
        raise ValueError(f"{folder} holds no evaluation results (results.jsonl)")
    out: dict[str, Any] = {}
    for scene, part in by_scene(rows).items():
        for (suite, method), st in summarize(part).items():
            out.setdefault(scene, {}).setdefault(method, {})[suite] = {
                "episodes": st["n"],
                "success": round(st["success"], 4),
                "interval95": [round(x, 4) for x in st["interval"]],
                "planner_calls": round(st["planner_calls"], 2),
                "verifier_calls": round(st["verifier_calls"], 2),
                "steps": round(st["steps"], 2),
                "hold_steps": round(st["hold_steps"], 2),
                "verifier_ms": round(st["verifier_ms"], 2),
            }
            if st["tokens_per_pass"] is not None:  # an autoregressive planner: what its decoding cost
                out[scene][method][suite].update(
                    target_passes=round(st["target_passes"], 2),
                    draft_passes=round(st["draft_passes"], 2),
                    tokens_per_pass=round(st["tokens_per_pass"], 4),
                )
    commands = folder / "commands.txt"
    record = {"commands": commands.read_text().splitlines() if commands.exists() else [], "results": out}
    served = {(r["planner"]["model"], r["planner"].get("weights")) for r in rows if "planner" in r}
    if served:  # which planners the rows ran on (rows recorded before they said so have no record)
        record["planners"] = [{"model": m, "weights": w} for m, w in sorted(served, key=str)]
    return record


GATE = "verifier-gate"  # the replan gate's folder and manifest name
AR = "ar-planner"  # the autoregressive planner's (the speculative-decoding baseline)


def _meta_file(name: str) -> str:
    return {"planner": "config.json", AR: "config.json", GATE: "gate.json"}.get(name, "verifier.json")


def add_gate(root: Path, gate: Path, operating_point: dict[str, Any] | None = None) -> dict[str, Any]:
    """Copy an exported replan gate to `root/verifier-gate` and list it in the manifest (replacing an
    earlier one), with its training record and its rollouts' settings; the other models untouched.
    `operating_point` (`OperatingPoint` fields) is stored in the shipped copy's gate.json: where `svvla-edge`
    runs it by default, refused unless the gate has that head and calibration."""
    from svvla.client.gate import GATE_CONFIG_FILE, OperatingPoint, TorchGate
    from svvla.train.rollouts import ROLLOUT_FILE

    if not TorchGate.is_gate_folder(gate):
        raise ValueError(f"{gate} is not an exported replan gate (no gate.json)")
    point = None
    if operating_point is not None:
        try:
            point = OperatingPoint(**operating_point)
        except ValueError as exc:
            raise ValueError(f"--operating-point: {exc}") from None
        TorchGate.load(gate).with_operating_point(point)  # refused before anything is copied

    def stamp(folder: Path) -> None:
        if point is not None:
            meta_file = folder / GATE_CONFIG_FILE
            meta = json.loads(meta_file.read_text())
            meta["operating_point"] = point.to_json()
            meta_file.write_text(json.dumps(meta, indent=2))

    def settings(training: dict[str, Any]) -> dict[str, Any]:
        folders = [Path(d) for d in training.get("data", []) + training.get("calibration_data", [])]
        return {str(d): json.loads((d / ROLLOUT_FILE).read_text()) for d in folders if (d / ROLLOUT_FILE).is_file()}

    return _add_model(root, GATE, gate, settings, prepare=stamp)


def add_ar(root: Path, planner: Path) -> dict[str, Any]:
    """Copy an exported autoregressive planner (`svvla train ar`) to `root/ar-planner` and list it in the
    manifest (replacing an earlier one), with its training record and its demonstrations' settings."""
    meta = planner / "config.json"
    if not meta.is_file() or json.loads(meta.read_text()).get("model") != "ar":
        raise ValueError(f"{planner} is not an exported ar planner (svvla train ar)")
    return _add_model(root, AR, planner, lambda training: _collections(training.get("data", [])))


def _collections(data: list[str]) -> dict[str, Any]:
    """How each dataset was recorded (`svvla data collect`'s settings; for DAgger data, which policy
    drove), by folder, for those whose settings file is there."""
    from svvla.sim.record import collection_file

    files = [collection_file(Path(d)) for d in data]
    return {str(f.parent): json.loads(f.read_text()) for f in files if f.is_file()}


def _read_manifest(root: Path) -> dict[str, Any]:
    """The manifest under `root`; a clear error when there is none."""
    path = root / MANIFEST
    if not path.is_file():
        raise ValueError(f"no {MANIFEST} under {root} (svvla checkpoints pack writes it)")
    return json.loads(path.read_text())


def _write_manifest(root: Path, manifest: dict[str, Any]) -> None:
    """Write the manifest under `root` atomically: a reader sees the old one or the new one, whole."""
    path = root / MANIFEST
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, path)


def _add_model(
    root: Path, name: str, source: Path, settings: Any, prepare: Callable[[Path], None] | None = None
) -> dict[str, Any]:
    """Copy `source` to `root/name` (then `prepare(root/name)`, before its files are hashed) and list it in the
    manifest with its training record and `settings(training)` (how its data was recorded), atomically; the
    other models untouched."""
    manifest = _read_manifest(root)
    target = root / name
    if target.resolve() != source.resolve():
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(source, target)
    if prepare is not None:
        prepare(target)
    files = {p.name: {"sha256": _sha256(p), "bytes": p.stat().st_size} for p in sorted(target.iterdir())}
    entry: dict[str, Any] = {"path": name, "files": files, "training": _record(target, _meta_file(name))}
    recorded = settings(entry["training"])
    before = manifest["models"].get(name, {})
    if not recorded and before.get("training") == entry["training"]:  # the same model again, its data gone here
        recorded = before.get("data_collection", {})
    if recorded:
        entry["data_collection"] = recorded
    manifest["models"][name] = entry
    manifest["total_bytes"] = sum(f["bytes"] for e in manifest["models"].values() for f in e["files"].values())
    if manifest["total_bytes"] > SIZE_LIMIT:
        raise ValueError(f"checkpoints would be {manifest['total_bytes'] / 2**20:.1f} MiB, over the limit")
    _write_manifest(root, manifest)
    return manifest


def pack(
    root: Path,
    planner: Path,
    verifier: Path,
    reports: dict[str, Path],
    evaluations: dict[str, Path] | None = None,
    ablations: dict[str, Path] | None = None,
    keep_results: list[str] | None = None,
) -> dict[str, Any]:
    """Copy the models under `root` (an ablation verifier not given is removed there, so none is
    left unlisted) and write the manifest; refuses more than `SIZE_LIMIT` bytes. `keep_results` names
    records of the manifest there to carry over verbatim: evaluations of a model the new pack ships
    unchanged (the autoregressive planner's, say), which would otherwise be lost with the old pack."""
    from svvla.checkpoints import verifier_folder
    from svvla.client.verifier import VARIANTS, variant_flags
    from svvla.sim.record import dataset_file

    ablations = ablations or {}
    kept = _kept_results(root, keep_results or [], set(reports) | set(evaluations or {}))
    known = [v for v in VARIANTS if v != "full"]
    unknown = set(ablations) - set(known)
    if unknown:
        raise ValueError(f"unknown ablation {sorted(unknown)}; known: {', '.join(known)}")
    for variant, source in ablations.items():  # all checked before anything under root changes
        meta = source / "verifier.json"
        cfg = json.loads(meta.read_text()).get("config", {}) if meta.is_file() else {}
        if variant_flags(cfg) != VARIANTS[variant]:
            raise ValueError(f"{source} is not a {variant} verifier")
    root.mkdir(parents=True, exist_ok=True)
    for variant in set(known) - set(ablations):
        shutil.rmtree(root / verifier_folder(variant), ignore_errors=True)
    for extra in (GATE, AR):  # a new pack lists no gate or ar planner until `add_gate` / `add_ar` adds one
        shutil.rmtree(root / extra, ignore_errors=True)
    models = [("planner", planner), ("verifier", verifier)]
    models += [(verifier_folder(v), source) for v, source in sorted(ablations.items())]
    entries: dict[str, Any] = {}
    for name, source in models:
        meta_file = _meta_file(name)
        if not (source / meta_file).is_file():
            raise ValueError(f"{source} is not an exported {name} (no {meta_file})")
        target = root / name
        if target.resolve() != source.resolve():
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(source, target)
        files = {p.name: {"sha256": _sha256(p), "bytes": p.stat().st_size} for p in sorted(target.iterdir())}
        entries[name] = {"path": name, "files": files, "training": _record(target, meta_file)}
        data = [dataset_file(Path(d)) for d in entries[name]["training"].get("data", [])]
        if data and all(d.is_file() for d in data):  # the data is not shipped: say how big it was
            entries[name]["data_bytes"] = sum(d.stat().st_size for d in data)
        collections = _collections(entries[name]["training"].get("data", []))  # and how it was recorded
        if collections:
            entries[name]["data_collection"] = collections
    total = sum(f["bytes"] for e in entries.values() for f in e["files"].values())
    if total > SIZE_LIMIT:
        limit = SIZE_LIMIT / 2**20
        raise ValueError(f"checkpoints are {total / 2**20:.1f} MiB together, over the {limit:.0f} MiB limit")
    results = dict(kept)
    for name, report in reports.items():
        data = json.loads(report.read_text())
        results[name] = {"summary": data["summary"], "config": data["config"]}
    for name, folder in (evaluations or {}).items():
        results[name] = evaluation_record(folder)
    manifest = {"total_bytes": total, "models": entries, "results": results}
    _write_manifest(root, manifest)
    return manifest


def _kept_results(root: Path, names: list[str], new: set[str]) -> dict[str, Any]:
    """The named records of the manifest under `root`, read before a pack replaces it."""
    if not names:
        return {}
    clash = sorted(set(names) & new)
    if clash:
        raise ValueError(f"{clash} would be both kept and recorded anew")
    old = _read_manifest(root).get("results", {}) if (root / MANIFEST).is_file() else {}
    missing = sorted(set(names) - set(old))
    if missing:
        raise ValueError(f"no record {missing} in {root / MANIFEST} to keep; it has {sorted(old)}")
    return {name: old[name] for name in names}


def record_results(root: Path, evaluations: dict[str, Path]) -> dict[str, Any]:
    """Put `svvla eval` folders into the manifest's results (a name given again is replaced), the
    models and their records untouched: for evaluations run after the models were packed, when the
    training data `pack` reads sizes and settings from may be gone."""
    if not evaluations:
        raise ValueError("name at least one evaluation (--eval NAME=DIR)")
    manifest = _read_manifest(root)
    records = {name: evaluation_record(folder) for name, folder in evaluations.items()}  # all read first
    manifest.setdefault("results", {}).update(records)
    _write_manifest(root, manifest)
    return manifest


def verify(root: Path) -> dict[str, Any]:
    """Check `root` against its manifest; raises ValueError naming the first mismatch."""
    from svvla.checkpoints import verifier_folder
    from svvla.client.verifier import VARIANTS, TorchVerifier, variant_flags
    from svvla.protocol.identity import PlannerIdentity
    from svvla.server.oft import OFTPlanner

    manifest = _read_manifest(root)
    for name, entry in manifest["models"].items():
        folder = root / entry["path"]
        for file, info in entry["files"].items():
            if _sha256(folder / file) != info["sha256"]:
                raise ValueError(f"{folder / file} does not match its sha256 in the manifest")
        if _record(folder, _meta_file(name)) != entry["training"]:
            raise ValueError(f"{name}'s training record differs from the manifest's")
    planner = PlannerIdentity.of(OFTPlanner.load(root / manifest["models"]["planner"]["path"]).spec())
    variant_of = {verifier_folder(v): v for v in VARIANTS}
    for name, entry in manifest["models"].items():
        if name == "planner":
            continue
        record = entry["training"].get("planner_identity")  # a checker reads this planner's F0
        trained_for = PlannerIdentity.from_json(record) if record else None
        if trained_for is not None and not trained_for.matches(planner):
            raise ValueError(f"{name} was trained for planner {trained_for}; the shipped planner is {planner}")
        if name == GATE:
            from svvla.client.gate import TorchGate

            TorchGate.load(root / entry["path"])
            continue
        if name == AR:
            from svvla.server.ar import ARPlanner

            ARPlanner.load(root / entry["path"])
            continue
        if name not in variant_of:
            raise ValueError(f"the manifest lists an unknown model {name!r}")
        cfg = TorchVerifier.load(root / entry["path"]).cfg
        if variant_flags(cfg) != VARIANTS[variant_of[name]]:
            raise ValueError(f"{name} is not the variant its name says")
    return manifest
