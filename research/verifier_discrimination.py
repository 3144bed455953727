"""Whether E_t tells when a replan would help: open-loop episodes (the plan executed `--horizon`
actions at a time) with the scripted expert labelling every state. At every step it records the
verifier's E_t against the planned action, and the distance (same E units) to the expert's action
of the stale planned action and of a fresh plan's first action made from this very state.

    python research/verifier_discrimination.py --suites spatial,object,goal --episodes 5

Prints, by index within the chunk, the mean E_t, the stale plan's and the fresh plan's error and
the verifier's own; per dimension, the same errors; and the AUC of E_t (all dimensions, without
the gripper, and the gripper alone) for "a replan would bring the action at least --benefit closer to the
expert's" (0.5: E_t carries no information; 1: perfect). SV-VLA can only work where the verifier's
error is well below the stale plan's.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
from svvla.client.gate import roc_auc

BUCKETS = ((1, 8), (8, 16), (16, 32), (32, 64))
DIMS = ("x", "y", "z", "roll", "pitch", "yaw", "grip")


def record(suite: str, seed: int, planner, verifier, horizon: int) -> tuple[dict[str, list], bool]:
    """One open-loop episode: per step the chunk index, and verifier/stale/fresh/expert actions (normalised)."""
    from svvla.client.deviation import normalize_action
    from svvla.protocol import Observation
    from svvla.sim.env import TabletopEnv
    from svvla.sim.expert import ExpertConfig, ScriptedExpert

    spec = planner.spec()
    low, high = np.asarray(spec.action_low), np.asarray(spec.action_high)
    env = TabletopEnv(suite)
    try:
        obs, _ = env.reset(seed=seed)
        expert = ScriptedExpert(env, ExpertConfig(noise=0.0), np.random.default_rng(seed))
        out: dict[str, list] = {k: [] for k in ("index", "ref", "stale", "fresh", "expert")}
        chunk, context, idx, success = None, None, 0, False
        while True:
            label = expert.act()  # every step, so the expert's phase follows the real state
            batch = planner.plan(
                [Observation(images=obs["images"], proprio=obs["proprio"], instruction=obs["instruction"])]
            )
            if chunk is None or idx >= horizon:
                chunk, context, idx = batch.actions[0], batch.contexts[0], 0
            stale = normalize_action(chunk[idx], low, high)
            ref = np.clip(verifier.reference_action(obs["images"][verifier.camera], context, stale), -1.0, 1.0)
            for key, value in (("index", idx), ("ref", ref), ("stale", stale),
                               ("fresh", normalize_action(batch.actions[0][0], low, high)),
                               ("expert", normalize_action(label, low, high))):  # fmt: skip
                out[key].append(value)
            obs, _, terminated, truncated, info = env.step(chunk[idx])
            idx += 1
            if terminated or truncated:
                success = bool(info.get("success", terminated))
                return out, success
    finally:
        env.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--suites", default="spatial,object,goal")
    parser.add_argument("--episodes", type=int, default=5, help="per suite")
    parser.add_argument("--first-seed", type=int, default=10_000, help="held-out seeds start here")
    parser.add_argument("--planner", type=Path, default=None, help="default: the shipped checkpoint")
    parser.add_argument("--verifier", type=Path, default=None, help="default: the shipped checkpoint")
    parser.add_argument("--horizon", type=int, default=64, help="actions executed per chunk")
    parser.add_argument("--benefit", type=float, default=0.1, help="E units a replan must gain to count")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import torch
    from svvla.checkpoints import default_planner_checkpoint, default_verifier_checkpoint
    from svvla.client.verifier import TorchVerifier
    from svvla.server.oft import OFTPlanner

    torch.set_num_threads(1)
    planner = OFTPlanner.load(args.planner or default_planner_checkpoint())
    verifier = TorchVerifier.load(args.verifier or default_verifier_checkpoint())
    runs: dict[str, list] = {k: [] for k in ("index", "ref", "stale", "fresh", "expert")}
    for suite in args.suites.split(","):
        for seed in range(args.first_seed, args.first_seed + args.episodes):
            out, success = record(suite, seed, planner, verifier, args.horizon)
            print(f"{suite} seed {seed}: {'success' if success else 'fail'} in {len(out['index'])} steps", flush=True)
            for key, values in out.items():
                runs[key] += values
    index = np.asarray(runs["index"])
    a = {k: np.asarray(runs[k]) for k in ("ref", "stale", "fresh", "expert")}
    err = {k: np.abs(a[k] - a["expert"]) for k in ("ref", "stale", "fresh")}  # per dimension
    e_t = np.abs(a["ref"] - a["stale"])
    checked = index > 0  # a chunk's first action is never checked

    print(f"\n{checked.sum()} checked steps, horizon {args.horizon}; errors in E units (mean |.| / 2)")
    print(f"{'chunk index':<12} {'steps':>6} {'E_t':>7} {'stale':>7} {'fresh':>7} {'verifier':>9}")
    for lo, hi in BUCKETS:
        k = (index >= lo) & (index < hi)
        if k.any():
            row = [e_t[k].mean() / 2, err["stale"][k].mean() / 2, err["fresh"][k].mean() / 2, err["ref"][k].mean() / 2]
            print(
                f"{f'{lo}-{hi - 1}':<12} {k.sum():>6} " + " ".join(f"{x:>7.3f}" for x in row[:3]) + f" {row[3]:>9.3f}"
            )
    print(f"\n{'dimension':<10} " + " ".join(f"{d:>6}" for d in DIMS))
    for name, key in (("stale", "stale"), ("fresh", "fresh"), ("verifier", "ref")):
        print(f"{name:<10} " + " ".join(f"{x / 2:>6.3f}" for x in err[key][checked].mean(0)))
    benefit = (err["stale"] - err["fresh"]).mean(1)[checked] / 2
    label = benefit > args.benefit
    arm = np.arange(e_t.shape[1]) != e_t.shape[1] - 1
    print(f"\nreplan would gain > {args.benefit}: {label.mean():.0%} of checked steps")
    print(f"AUC of E_t: {roc_auc(e_t[checked].mean(1), label):.3f} (all dimensions), "
          f"{roc_auc(e_t[checked][:, arm].mean(1), label):.3f} (arm only), "
          f"{roc_auc(e_t[checked][:, ~arm].mean(1), label):.3f} (gripper only); "
          f"with the true stale error as E_t: {roc_auc(err['stale'][checked].mean(1), label):.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
