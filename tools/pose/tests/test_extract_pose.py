"""The pose extractor (tools/pose/extract_pose.py), run from the pose environment .venv-pose.

This file runs under any Python (scripts/test.sh runs it with .venv's pytest): the
extractor itself always runs as a subprocess of .venv-pose's Python, which
scripts/setup-python.sh makes.

Tolerance of the landmarks against the committed file
(sim/data/motion/video/6_freekick.landmarks.json): on the machine that made it the output
is identical byte for byte (BlazePose on the CPU is deterministic); on another CPU
TFLite/XNNPACK picks other kernels (other rounding), and each coordinate may differ. The
bounds are twice the largest difference measured across kernel choices
(sim/data/motion/LANDMARKS.md, "Across CPUs"): an AVX2-only AMD EPYC gave 1.064 cm, 9.86
px, 0.031; the same extractor under qemu-user as a CPU without AVX2 and FMA (SandyBridge)
1.418 cm, 10.09 px, 0.043; so WORLD_TOL_M 0.03 m, IMAGE_TOL_PX 21 px, VIS_TOL 0.09. The
filled frames must be the same.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
POSE_PYTHON = ROOT / ".venv-pose" / "bin" / "python"
EXTRACTOR = ROOT / "tools" / "pose" / "extract_pose.py"
VIDEO = ROOT / "sim" / "data" / "video" / "6_freekick.mp4"
COMMITTED = ROOT / "sim" / "data" / "motion" / "video" / "6_freekick.landmarks.json"

WORLD_TOL_M = 0.03
IMAGE_TOL_PX = 21.0
VIS_TOL = 0.09


def run_extractor(video: Path, out: Path) -> subprocess.CompletedProcess:
    if not POSE_PYTHON.exists():
        pytest.fail(f"{POSE_PYTHON} is missing: run `bash scripts/setup-python.sh`")
    return subprocess.run(
        [str(POSE_PYTHON), str(EXTRACTOR), str(video), "--out", str(out), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )


def max_diff(a, b) -> float:
    return max(abs(x - y) for pa, pb in zip(a, b) for x, y in zip(pa, pb))


def test_6_freekick_landmarks_match_the_committed_file(tmp_path):
    out = tmp_path / "6_freekick.landmarks.json"
    r = run_extractor(VIDEO, out)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["frames"] == 36 and summary["detected_frames"] == 36
    # The first frame's call (model load included) timed apart from the steady rate.
    assert 0 < summary["estimate_first_frame_s"] < summary["estimate_s"], summary
    assert summary["estimate_steady_frames_per_s"] >= summary["estimate_frames_per_s"] > 0, summary
    new, old = json.loads(out.read_text()), json.loads(COMMITTED.read_text())
    assert new["format"] == old["format"] == "marta-landmarks/1"
    assert new["source"] == old["source"]
    assert new["video"] == old["video"]
    assert new["estimator"] == old["estimator"]
    assert new["summary"]["filled_frames"] == old["summary"]["filled_frames"]
    assert len(new["frames"]) == len(old["frames"]) == 36
    worst = {"world": 0.0, "image": 0.0, "visibility": 0.0}
    for fn, fo in zip(new["frames"], old["frames"]):
        assert (fn["index"], fn["detected"], fn["filled"]) == (fo["index"], fo["detected"], fo["filled"])
        assert len(fn["world"]) == len(fn["image"]) == len(fn["visibility"]) == 33
        worst["world"] = max(worst["world"], max_diff(fn["world"], fo["world"]))
        worst["image"] = max(worst["image"], max_diff(fn["image"], fo["image"]))
        worst["visibility"] = max(
            worst["visibility"], max(abs(x - y) for x, y in zip(fn["visibility"], fo["visibility"]))
        )
    assert worst["world"] <= WORLD_TOL_M, worst
    assert worst["image"] <= IMAGE_TOL_PX, worst
    assert worst["visibility"] <= VIS_TOL, worst


def test_the_world_landmarks_are_hip_centred_camera_axes():
    doc = json.loads(COMMITTED.read_text())
    names = doc["landmark_names"]
    lh, rh, nose, la = (names.index(k) for k in ("left_hip", "right_hip", "nose", "left_ankle"))
    for f in doc["frames"]:
        w = f["world"]
        mid = [(a + b) / 2 for a, b in zip(w[lh], w[rh])]
        assert max(abs(c) for c in mid) < 0.02, (f["index"], mid)
        # y down: the nose above (negative y), the ankle below (positive y) the hips.
        assert w[nose][1] < -0.3 and w[la][1] > 0.3, f["index"]


def black_video(path: Path, frames: int = 8) -> None:
    code = (
        "import cv2, numpy as np, sys\n"
        "w = cv2.VideoWriter(sys.argv[1], cv2.VideoWriter_fourcc(*'mp4v'), 25.0, (320, 240))\n"
        "assert w.isOpened()\n"
        f"[w.write(np.zeros((240, 320, 3), np.uint8)) for _ in range({frames})]\n"
        "w.release()\n"
    )
    subprocess.run([str(POSE_PYTHON), "-c", code, str(path)], check=True, timeout=60)


@pytest.mark.parametrize(
    "case, expected",
    [
        ("missing", "no such file"),
        ("empty", "empty file (0 bytes)"),
        ("text", "not a video that can be decoded"),
        ("truncated", "truncated or damaged MP4: the container (20000 bytes) has no decodable video frame"),
        ("truncated_half", "truncated video: the container declares 36 frames but only"),
        ("no_person", "no person detected in any of the 8 frames"),
    ],
)
def test_bad_input_is_one_line_a_nonzero_exit_and_no_file(tmp_path, case, expected):
    video = tmp_path / f"{case}.mp4"
    if case == "empty":
        video.write_bytes(b"")
    elif case == "text":
        video.write_text("this is not a video\n" * 50)
    elif case == "truncated":
        video.write_bytes(VIDEO.read_bytes()[:20_000])
    elif case == "truncated_half":
        video.write_bytes(VIDEO.read_bytes()[: VIDEO.stat().st_size // 2])
    elif case == "no_person":
        black_video(video)
    out = tmp_path / "out" / "x.landmarks.json"
    r = run_extractor(video, out)
    assert r.returncode == 1, (r.returncode, r.stderr)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"extract_pose: {video}: ") and expected in lines[0], lines[0]
    assert "Traceback" not in r.stderr
    assert not out.exists()
    leftovers = list(out.parent.iterdir()) if out.parent.exists() else []
    assert leftovers == [], leftovers


FILTER_CHECK = r"""
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np
import extract_pose as e
from scipy.signal import butter, filtfilt

rng = np.random.default_rng(0)
worst = 0.0
for order in (1, 2, 3, 4):
    for wn in (0.05, 0.3, 0.8):
        b, a = butter(order, wn)
        b2, a2 = e.butter_lowpass(order, wn)
        assert np.allclose(b, b2, rtol=1e-12, atol=1e-15), (order, wn, b, b2)
        assert np.allclose(a, a2, rtol=1e-12, atol=1e-15), (order, wn, a, a2)
        for n in (2, 3, 7, 36, 300):
            x = rng.normal(size=(n, 4)).cumsum(axis=0)
            pad = min(3 * max(len(a), len(b)), n - 1)
            want = filtfilt(b, a, x, axis=0, padtype="odd", padlen=pad)
            got = e.filtfilt_odd(b2, a2, x, pad)
            assert got.shape == want.shape, (got.shape, want.shape)
            worst = max(worst, float(np.abs(got - want).max()))
print(worst)
"""


def test_the_numpy_filter_is_scipys_butter_and_filtfilt():
    # The extractor filters in numpy (scipy.signal's import costs as much as the pose model's
    # run); here it is held to scipy's design and zero-phase filtering, which .venv-pose has.
    if not POSE_PYTHON.exists():
        pytest.fail(f"{POSE_PYTHON} is missing: run `bash scripts/setup-python.sh`")
    r = subprocess.run(
        [str(POSE_PYTHON), "-c", FILTER_CHECK, str(EXTRACTOR.parent)], capture_output=True, text=True, timeout=120
    )
    assert r.returncode == 0, r.stderr
    assert float(r.stdout) < 1e-9, r.stdout
