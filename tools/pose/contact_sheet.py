#!/usr/bin/env python3
"""Contact sheet of a video kick and its reference: one PNG, six key frames side by side.

    .venv-pose/bin/python tools/pose/contact_sheet.py --landmarks CLIP.landmarks.json \
        --ref REF.json --out SHEET.png [--video VIDEO]

Rows, for each key frame (columns):

1. the video frame with its 2D landmarks (BlazePose's skeleton; the person's left side
   blue, right side red); without ``--video`` the landmarks are drawn on a blank frame;
2. the human's 3D skeleton (the world landmarks, metres, hip-centred, z up), seen from the
   camera's side, turned 25 degrees for depth;
3. Marta's retargeted pose: her key points (``robot_points_m`` of the reference: forward
   kinematics of the reference's joint angles), the retargeted human key points in grey
   (``points_m``), the ball and the ground, in the reference's frame (x along the
   player-ball line, z up).

Key frames: the first and last frame, the strike (the reference's ``strike_time_s``), a
third and two thirds of the way to it, and half-way from it to the end. Reference times
map to video frames by the fraction of the clip's duration (the same if the reference was
slowed down uniformly). Run by ``marta motion from-video --plots DIR``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from extract_pose import LANDMARK_NAMES, quiet_stderr  # noqa: E402

#: BlazePose's skeleton (mediapipe.solutions.pose.POSE_CONNECTIONS).
POSE_CONNECTIONS = [
    (0, 1), (1, 2), (2, 3), (3, 7), (0, 4), (4, 5), (5, 6), (6, 8), (9, 10),
    (11, 12), (11, 13), (13, 15), (15, 17), (15, 19), (15, 21), (17, 19),
    (12, 14), (14, 16), (16, 18), (16, 20), (16, 22), (18, 20),
    (11, 23), (12, 24), (23, 24), (23, 25), (24, 26), (25, 27), (26, 28),
    (27, 29), (28, 30), (29, 31), (30, 32), (27, 31), (28, 32),
]  # fmt: skip

#: Marta's key-point skeleton (names of the reference's keypoint_names).
ROBOT_EDGES = [
    ("pelvis", "left_hip"), ("pelvis", "right_hip"),
    ("left_hip", "left_knee"), ("left_knee", "left_ankle"), ("left_ankle", "left_toe"),
    ("right_hip", "right_knee"), ("right_knee", "right_ankle"), ("right_ankle", "right_toe"),
    ("pelvis", "chest"), ("chest", "neck"), ("neck", "head"),
    ("neck", "left_shoulder"), ("left_shoulder", "left_elbow"), ("left_elbow", "left_wrist"),
    ("neck", "right_shoulder"), ("right_shoulder", "right_elbow"), ("right_elbow", "right_wrist"),
]  # fmt: skip

LEFT, RIGHT, MID = "#1f5fd6", "#d62728", "#333333"


def side_colour(name_a: str, name_b: str) -> str:
    if name_a.startswith("left") or name_b.startswith("left"):
        return LEFT
    if name_a.startswith("right") or name_b.startswith("right"):
        return RIGHT
    return MID


def key_frames(n: int, strike_u: float) -> list[int]:
    s = min(max(strike_u, 0.0), 1.0) * (n - 1)
    cand = [0, s / 3, 2 * s / 3, s, s + (n - 1 - s) / 2, n - 1]
    out = []
    for c in cand:
        i = int(round(c))
        if i not in out:
            out.append(i)
    # Fill up to six with the frames farthest from those already chosen.
    while len(out) < min(6, n):
        best = max(range(n), key=lambda i: min(abs(i - j) for j in out))
        out.append(best)
    return sorted(out)


def read_frames(video: Path, wanted: list[int]):
    import cv2

    with quiet_stderr():
        cap = cv2.VideoCapture(str(video))
        frames, i = {}, 0
        while cap.isOpened():
            ok, f = cap.read()
            if not ok:
                break
            if i in wanted:
                frames[i] = cv2.cvtColor(f, cv2.COLOR_BGR2RGB)
            i += 1
        cap.release()
    return frames


def equal_box(ax, pts, pad=0.1):
    """Equal scales on the three axes of a 3D plot, around all the points."""
    lo, hi = pts.min(axis=0) - pad, pts.max(axis=0) + pad
    c, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(c[0] - r, c[0] + r)
    ax.set_ylim(c[1] - r, c[1] + r)
    ax.set_zlim(max(c[2] - r, lo[2] - 0.02), max(c[2] - r, lo[2] - 0.02) + 2 * r)
    ax.set_box_aspect((1, 1, 1))


def sheet(lm: dict, ref: dict, out: Path, video: Path | None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    frames = lm["frames"]
    n = len(frames)
    names = LANDMARK_NAMES
    rf = ref["frames"]
    dur = ref["duration_s"]
    strike = ref["retarget"]["strike_time_s"]
    keys = key_frames(n, strike / dur if dur > 0 else 0.0)
    images = read_frames(video, keys) if video is not None else {}
    w, h = lm["video"]["width"], lm["video"]["height"]
    kp = ref["keypoint_names"]
    ball = np.array(ref["retarget"]["ball_m"])

    def ref_frame(i: int) -> dict:
        t = (i / (n - 1)) * dur if n > 1 else 0.0
        return min(rf, key=lambda f: abs(f["t_s"] - t))

    # Camera axes (x right, y down, z away) to z up (x away from the camera, y left).
    def z_up(p):
        p = np.asarray(p)
        return np.stack([p[..., 2], -p[..., 0], -p[..., 1]], axis=-1)

    human = {i: z_up(frames[i]["world"]) for i in keys}
    robot = {i: np.array(ref_frame(i)["robot_points_m"]) for i in keys}
    retargeted = {i: np.array(ref_frame(i)["points_m"]) for i in keys}
    all_h = np.concatenate(list(human.values()))
    all_r = np.concatenate(list(robot.values()) + [ball[None, :]])

    cols = len(keys)
    fig = plt.figure(figsize=(3.1 * cols, 9.6), dpi=100)
    mirrored = ref["retarget"].get("mirrored", False)
    fig.suptitle(
        f"{ref['clip']['id']}: {n} frames at {lm['video']['fps']:.2f} fps, "
        f"kicking foot {ref['retarget'].get('kicking_foot_in_clip', '?')}"
        f"{' (mirrored: Marta kicks with her right)' if mirrored else ''}, strike at {strike:.2f} s   "
        f"[left side blue, right side red]",
        fontsize=12,
    )
    strike_frame = int(round(min(max(strike / dur if dur > 0 else 0.0, 0.0), 1.0) * (n - 1)))
    for c, i in enumerate(keys):
        f = frames[i]
        tag = f"frame {i}, t = {f['t_s']:.2f} s" + ("  STRIKE" if i == strike_frame else "")
        if f["filled"]:
            tag += " (filled)"
        # 1. Video + 2D landmarks.
        ax = fig.add_subplot(3, cols, c + 1)
        if i in images:
            ax.imshow(images[i])
        else:
            ax.imshow(np.full((h, w, 3), 235, dtype=np.uint8))
        uv = np.array(f["image"])
        for a, b in POSE_CONNECTIONS:
            ax.plot(uv[[a, b], 0], uv[[a, b], 1], "-", color=side_colour(names[a], names[b]), lw=1.6)
        ax.scatter(uv[:, 0], uv[:, 1], s=5, c="yellow", zorder=3)
        # Crop around the person (the sheet would be mostly pitch otherwise).
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        half = 0.5 * max(hi[0] - lo[0], hi[1] - lo[1]) * 1.25 + 10
        cx, cy = (lo + hi) / 2
        ax.set_xlim(cx - half, cx + half)
        ax.set_ylim(cy + half, cy - half)
        ax.set_title(tag, fontsize=10)
        ax.axis("off")
        # 2. Human 3D skeleton.
        ax = fig.add_subplot(3, cols, cols + c + 1, projection="3d")
        p = human[i]
        for a, b in POSE_CONNECTIONS:
            ax.plot(p[[a, b], 0], p[[a, b], 1], p[[a, b], 2], "-", color=side_colour(names[a], names[b]), lw=1.6)
        equal_box(ax, all_h, pad=0.05)
        ax.view_init(elev=8, azim=180 - 25)
        ax.set_title("human 3D (hip-centred, z up; grid: m)", fontsize=9)
        ax.set_xticklabels([])
        ax.set_yticklabels([])
        ax.tick_params(labelsize=6)
        # 3. Marta.
        ax = fig.add_subplot(3, cols, 2 * cols + c + 1, projection="3d")
        r, q = robot[i], retargeted[i]
        for a, b in ROBOT_EDGES:
            ia, ib = kp.index(a), kp.index(b)
            ax.plot(q[[ia, ib], 0], q[[ia, ib], 1], q[[ia, ib], 2], "-", color="#aaaaaa", lw=1.0)
            ax.plot(r[[ia, ib], 0], r[[ia, ib], 1], r[[ia, ib], 2], "-", color=side_colour(a, b), lw=2.4)
        ax.scatter(*ball, s=60, c="black")
        lo, hi = all_r.min(axis=0) - 0.05, all_r.max(axis=0) + 0.05
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 6), np.linspace(lo[1], hi[1], 6))
        ax.plot_wireframe(gx, gy, np.zeros_like(gx), color="#88bb88", lw=0.4)
        equal_box(ax, all_r, pad=0.05)
        ax.view_init(elev=10, azim=-70)
        ax.set_title("Marta (grey: retargeted human; ball)", fontsize=9)
        ax.set_xlabel("x (line of play)", fontsize=7, labelpad=-8)
        ax.tick_params(labelsize=6, pad=-2)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    tmp = out.with_name("." + out.name + ".tmp.png")
    try:
        fig.savefig(tmp)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--landmarks", type=Path, required=True)
    p.add_argument("--ref", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--video", type=Path)
    a = p.parse_args(argv)
    try:
        lm = json.loads(a.landmarks.read_text())
        ref = json.loads(a.ref.read_text())
        a.out.parent.mkdir(parents=True, exist_ok=True)
        sheet(lm, ref, a.out, a.video)
    except Exception as e:  # one line, never a traceback
        print(f"contact_sheet: {a.out}: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
