"""How large the objects appear in the front (agentview) camera, for the current framing and a candidate.

The planner has to find *the named* object in this image; at 128 x 128 a 4 cm cube covers a few
dozen pixels. This renders seeded scenes of a suite with the scene's own camera and with a candidate
pose, counts each movable object's visible pixels (MuJoCo's segmentation render), and writes the
two views side by side:

    python research/camera_framing.py --suite object --seeds 20 --out camera_framing.png
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np


def camera_quat(pitch_deg: float) -> np.ndarray:
    """Orientation of a camera whose image x is world +y, looking toward -x and `pitch_deg` below horizontal."""
    p = np.radians(pitch_deg)
    x, y = np.array([0.0, 1.0, 0.0]), np.array([-np.sin(p), 0.0, np.cos(p)])
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.stack([x, y, np.cross(x, y)], 1).flatten())
    return quat


def main() -> None:
    from PIL import Image
    from svvla.sim.env import TabletopEnv
    from svvla.sim.renderers import keep

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="object")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--pos", type=float, nargs=3, default=(0.40, 0.0, 0.50), help="candidate camera position")
    parser.add_argument("--pitch", type=float, default=54.0, help="candidate pitch below horizontal, degrees")
    parser.add_argument("--fovy", type=float, default=52.0)
    parser.add_argument("--out", default="camera_framing.png")
    args = parser.parse_args()

    env = TabletopEnv(args.suite)
    model, cam = env.model, env.model.camera("agentview").id
    current = (model.cam_pos[cam].copy(), model.cam_quat[cam].copy(), float(model.cam_fovy[cam]))
    candidate = (np.array(args.pos), camera_quat(args.pitch), args.fovy)
    movable = [o.name for o in env.suite.objects() if o.movable]
    seg = keep(mujoco.Renderer(model, env.image_size, env.image_size))
    seg.enable_segmentation_rendering()
    areas: dict[str, list[int]] = {"current": [], "candidate": []}
    views = []
    for seed in range(args.seeds):
        env.reset(seed=10_000 + seed)
        row = []
        for name, (pos, quat, fovy) in (("current", current), ("candidate", candidate)):
            model.cam_pos[cam], model.cam_quat[cam], model.cam_fovy[cam] = pos, quat, fovy
            mujoco.mj_forward(model, env.data)
            seg.update_scene(env.data, camera="agentview")
            ids = seg.render()[..., 0]
            for obj in movable:
                areas[name].append(int((ids == model.geom(obj).id).sum()))
            if seed == 0:
                row.append(env._render("agentview"))
        if row:
            views.append(np.concatenate(row, 1))
    env.close()
    for name, pos in (("current", current), ("candidate", candidate)):
        a = np.array(areas[name])
        print(
            f"{name:9s} pos {np.round(pos[0], 3).tolist()} fovy {pos[2]:.0f}: object pixels per object "
            f"median {np.median(a):.0f}, 10th percentile {np.percentile(a, 10):.0f}, out of view {np.mean(a == 0):.0%}"
        )
    Image.fromarray(views[0]).resize((views[0].shape[1] * 3, views[0].shape[0] * 3), Image.NEAREST).save(args.out)
    print(f"seed 10000 in both framings: {args.out}")


if __name__ == "__main__":
    main()
