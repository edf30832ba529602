#!/usr/bin/env python3
"""Video of a person to a landmark file (format ``marta-landmarks/1``): 3D pose per frame.

Run it from the pose environment (``bash scripts/setup-python.sh`` makes ``.venv-pose``)::

    .venv-pose/bin/python tools/pose/extract_pose.py VIDEO --out CLIP.landmarks.json [--json]

The estimator is MediaPipe's BlazePose (``mediapipe.solutions.pose``, mediapipe 0.10.14,
whose wheel carries the models: it runs offline), in tracking mode (``static_image_mode``
off), ``model_complexity`` 1 (the "full" landmark model: the only one the wheel carries;
0 and 2 would be downloaded, which this tool never does), MediaPipe's own landmark smoothing off (this tool filters,
below). Per frame it gives 33 world landmarks (m, origin half-way between the hips, axes
of the camera: x right, y down, z away from the camera), 33 image landmarks (px) and a
visibility per landmark. The file format is documented in ``sim/data/motion/LANDMARKS.md``;
``sim/src/motion/landmarks.rs`` reads it.

Processing, in this order:

1. **Decode** every frame (OpenCV). A file that is missing, empty, not a video, or whose
   container declares more frames than can be decoded (a truncated download) is refused.
2. **Estimate** the pose of each frame, tracking from frame to frame. Then a frame
   without a confident pose (step 3) next to one with it is looked at again: a crop around
   the neighbour's person (1.6 times its landmarks' extent), scaled to 384 px, in
   BlazePose's single-image mode (its person detector misses people who are small in the
   frame, e.g. a run-up seen from afar). A crop pose that is confident replaces the frame's
   (``recovered``); this repeats outwards from the good frames until nothing changes.
3. **Judge** each frame: it is *low-visibility* when no person was found in it, or when
   the mean visibility of the 12 trunk and leg landmarks (shoulders, hips, knees, ankles,
   heels, toes) is below
   ``--min-visibility`` (0.5).
4. **Fill** runs of low-visibility frames of at most ``--max-gap`` (5) consecutive frames by
   linear interpolation of every coordinate between the good frames either side (a run at
   the start or the end takes the nearest good frame). A longer run is refused, naming
   its frames. A video with no person in any frame is refused as such.
5. **Filter** every coordinate (world and image) with a zero-phase low-pass: a 2nd-order
   Butterworth at ``--cutoff-hz`` (8 Hz; at most 0.8 of the Nyquist rate), run forward and
   backward (as ``scipy.signal.filtfilt``, odd padding; in numpy, see ``filtfilt_odd``), so it adds no lag and the strike
   instant stays where it was. Visibility is not filtered.

Failures print ONE line on stderr (``extract_pose: <file>: <what is wrong>``), exit with
status 1 and leave no output file (the file is written to a temporary name beside the
output and renamed when complete). MediaPipe's and FFmpeg's own log lines are kept off
stderr.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

FORMAT = "marta-landmarks/1"

#: BlazePose's 33 landmarks, in its order; "left" and "right" are the person's own sides.
LANDMARK_NAMES = [
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
]
LANDMARK_COUNT = len(LANDMARK_NAMES)

#: The landmarks a frame's visibility is judged on: trunk and legs (what a kick reference needs most).
JUDGED_LANDMARKS = [
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
    "left_shoulder",
    "right_shoulder",
]

#: BlazePose "full": the landmark model inside the mediapipe wheel (module doc).
MODEL_COMPLEXITY = 1
DEFAULT_MIN_VISIBILITY = 0.5
DEFAULT_MAX_GAP = 5
DEFAULT_CUTOFF_HZ = 8.0
FILTER_ORDER = 2
#: Second pass (module doc, step 2): the crop around the neighbour's person is this many
#: times the landmarks' extent, scaled to CROP_PX on its long side.
CROP_MARGIN = 1.6
CROP_PX = 384
#: The cut-off never goes above this fraction of the Nyquist rate (fps / 2).
MAX_CUTOFF_OF_NYQUIST = 0.8


class Refusal(Exception):
    """The input cannot give a landmark file; the message is the one line the user sees."""


@contextmanager
def quiet_stderr():
    """Send what native code (MediaPipe, TFLite, FFmpeg) writes to fd 2 to /dev/null."""
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def looks_like_mp4(path: Path) -> bool:
    """An ISO base media file (MP4/MOV) has the box type ``ftyp`` at byte 4."""
    with open(path, "rb") as f:
        head = f.read(12)
    return len(head) >= 8 and head[4:8] == b"ftyp"


def decode(path: Path):
    """All frames (BGR uint8), fps, (width, height). Refuses what is not a whole video."""
    import cv2

    if not path.exists():
        raise Refusal("no such file")
    if not path.is_file():
        raise Refusal("not a regular file")
    size = path.stat().st_size
    if size == 0:
        raise Refusal("empty file (0 bytes)")
    with quiet_stderr():
        cap = cv2.VideoCapture(str(path))
        try:
            opened = cap.isOpened()
            fps = cap.get(cv2.CAP_PROP_FPS) if opened else 0.0
            declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if opened else 0
            frames = []
            while opened:
                ok, frame = cap.read()
                if not ok:
                    break
                frames.append(frame)
        finally:
            cap.release()
    if not opened or not frames:
        if looks_like_mp4(path):
            raise Refusal(f"truncated or damaged MP4: the container ({size} bytes) has no decodable video frame")
        raise Refusal(f"not a video that can be decoded ({size} bytes; OpenCV/FFmpeg found no video stream)")
    if declared > len(frames):
        raise Refusal(
            f"truncated video: the container declares {declared} frames but only {len(frames)} could be decoded"
        )
    if not (fps > 0.0 and fps < 1000.0):
        raise Refusal(f"the video declares no usable frame rate ({fps})")
    h, w = frames[0].shape[:2]
    return frames, float(fps), (int(w), int(h))


def judged_visibility(vis, detected):
    """Per frame: the mean visibility of JUDGED_LANDMARKS (0 where no person was found)."""
    import numpy as np

    idx = [LANDMARK_NAMES.index(k) for k in JUDGED_LANDMARKS]
    return np.where(detected, vis[:, idx].mean(axis=1), 0.0)


def _store(r, i, world, image, vis, to_px):
    for j, (lw, li) in enumerate(zip(r.pose_world_landmarks.landmark, r.pose_landmarks.landmark)):
        world[i, j] = (lw.x, lw.y, lw.z)
        image[i, j] = to_px(li.x, li.y)
        vis[i, j] = li.visibility


def estimate(frames, model_complexity: int, settings: dict, min_visibility: float):
    """BlazePose on every frame (module doc, step 2): world (n,33,3), image (n,33,2) px,
    visibility (n,33), detected (n,), recovered (n,) (found again in a zoomed crop), and
    the wall time of the first frame's call (s; it includes loading the model)."""
    import cv2
    import numpy as np

    with quiet_stderr():
        import mediapipe as mp

        n = len(frames)
        world = np.zeros((n, LANDMARK_COUNT, 3))
        image = np.zeros((n, LANDMARK_COUNT, 2))
        vis = np.zeros((n, LANDMARK_COUNT))
        detected = np.zeros(n, dtype=bool)
        recovered = np.zeros(n, dtype=bool)
        h, w = frames[0].shape[:2]
        # The first frame's call also initialises the graph and loads the model (~0.3 s).
        first_frame_s = 0.0
        with mp.solutions.pose.Pose(
            static_image_mode=settings["static_image_mode"],
            model_complexity=model_complexity,
            smooth_landmarks=settings["smooth_landmarks"],
            enable_segmentation=False,
            min_detection_confidence=settings["min_detection_confidence"],
            min_tracking_confidence=settings["min_tracking_confidence"],
        ) as pose:
            for i, frame in enumerate(frames):
                t0 = time.perf_counter()
                r = pose.process(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
                if i == 0:
                    first_frame_s = time.perf_counter() - t0
                if r.pose_world_landmarks is None or r.pose_landmarks is None:
                    continue
                detected[i] = True
                _store(r, i, world, image, vis, lambda x, y: (x * w, y * h))
        # Second pass: a frame without a confident pose next to one with it is looked at
        # again in a crop around the neighbour's person, scaled to CROP_PX (BlazePose's
        # detector misses people that are small in the frame), until nothing changes.
        good = judged_visibility(vis, detected) >= min_visibility
        tried = set()
        if good.all() or not good.any():
            return world, image, vis, detected, recovered, first_frame_s
        with mp.solutions.pose.Pose(
            static_image_mode=True,
            model_complexity=model_complexity,
            enable_segmentation=False,
            min_detection_confidence=settings["min_detection_confidence"],
        ) as still:
            changed = True
            while changed and good.any() and not good.all():
                changed = False
                for i in range(n):
                    if good[i]:
                        continue
                    for j in (i - 1, i + 1):
                        if not (0 <= j < n and good[j]) or (i, j) in tried:
                            continue
                        tried.add((i, j))
                        lo, hi = image[j].min(axis=0), image[j].max(axis=0)
                        c, half = (lo + hi) / 2, 0.5 * CROP_MARGIN * (hi - lo).max() + 10.0
                        x0, y0 = int(max(c[0] - half, 0)), int(max(c[1] - half, 0))
                        x1, y1 = int(min(c[0] + half, w)), int(min(c[1] + half, h))
                        if x1 - x0 < 8 or y1 - y0 < 8:
                            continue
                        scale = CROP_PX / max(x1 - x0, y1 - y0)
                        crop = cv2.resize(frames[i][y0:y1, x0:x1], None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
                        r = still.process(cv2.cvtColor(crop, cv2.COLOR_BGR2RGB))
                        if r.pose_world_landmarks is None or r.pose_landmarks is None:
                            continue
                        ch, cw = crop.shape[:2]
                        cand = [np.zeros((1, LANDMARK_COUNT, 3)), np.zeros((1, LANDMARK_COUNT, 2)), np.zeros((1, LANDMARK_COUNT))]
                        _store(r, 0, *cand, lambda x, y: (x0 + x * cw / scale, y0 + y * ch / scale))
                        if judged_visibility(cand[2], np.array([True]))[0] >= min_visibility:
                            world[i], image[i], vis[i] = cand[0][0], cand[1][0], cand[2][0]
                            detected[i] = recovered[i] = good[i] = changed = True
                            break
    return world, image, vis, detected, recovered, first_frame_s


def runs(mask):
    """(start, end inclusive) of each run of True in a boolean sequence."""
    out, start = [], None
    for i, m in enumerate(mask):
        if m and start is None:
            start = i
        if not m and start is not None:
            out.append((start, i - 1))
            start = None
    if start is not None:
        out.append((start, len(mask) - 1))
    return out


def frames_text(rs) -> str:
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in rs)


def fill(world, image, vis, detected, min_visibility: float, max_gap: int):
    """Judge and fill low-visibility frames (module doc, steps 3-4). Returns the boolean
    array of filled frames and the per-frame leg visibility."""
    import numpy as np

    n = len(detected)
    leg_vis = judged_visibility(vis, detected)
    low = ~detected | ~(leg_vis >= min_visibility)
    if not detected.any():
        raise Refusal(f"no person detected in any of the {n} frames")
    if low.all():
        raise Refusal(
            f"no frame of the {n} has a confident pose (mean trunk/leg visibility >= {min_visibility}; best {leg_vis.max():.2f})"
        )
    gaps = runs(low)
    long = [(a, b) for a, b in gaps if b - a + 1 > max_gap]
    if long:
        raise Refusal(
            f"frames {frames_text(long)} of {n} have no confident pose (no person, or mean trunk/leg visibility < "
            f"{min_visibility}): more than {max_gap} consecutive frames, the most that are filled by interpolation"
        )
    good = np.flatnonzero(~low)
    t = np.arange(n, dtype=float)
    for arr in (world, image):
        flat = arr.reshape(n, -1)
        for c in range(flat.shape[1]):
            flat[low, c] = np.interp(t[low], good.astype(float), flat[good, c])
    # A filled frame's visibility is the lower of its neighbours' (nothing was seen there).
    for a, b in gaps:
        left = vis[a - 1] if a > 0 else vis[b + 1]
        right = vis[b + 1] if b + 1 < n else vis[a - 1]
        vis[a : b + 1] = np.minimum(left, right)
    return low, leg_vis


def butter_lowpass(order: int, wn: float):
    """Digital Butterworth low-pass of `order`, cut-off `wn` (a fraction of Nyquist), as
    (b, a): scipy.signal.butter(order, wn)'s design (analogue prototype, pre-warped
    cut-off, bilinear transform), in numpy; importing scipy.signal takes ~1.3 s, as long
    as the pose model runs on a clip. tests/test_extract_pose.py checks it against scipy."""
    import numpy as np

    m = np.arange(-order + 1, order, 2)
    p = -np.exp(1j * np.pi * m / (2 * order))
    warped = 4.0 * np.tan(np.pi * wn / 2.0)
    p = warped * p
    k = warped**order
    pz = (4.0 + p) / (4.0 - p)
    kz = k * np.real(1.0 / np.prod(4.0 - p))
    b = kz * np.poly(-np.ones(order))
    a = np.real(np.poly(pz))
    return b, a


def _lfilter(b, a, x, zi):
    """Direct form II transposed along axis 0 of `x` (a[0] = 1), from the state `zi`."""
    import numpy as np

    z = zi.copy()
    y = np.empty_like(x)
    n = len(b) - 1
    for t in range(x.shape[0]):
        y[t] = b[0] * x[t] + z[0]
        for i in range(n - 1):
            z[i] = b[i + 1] * x[t] + z[i + 1] - a[i + 1] * y[t]
        z[n - 1] = b[n] * x[t] - a[n] * y[t]
    return y


def filtfilt_odd(b, a, x, padlen: int):
    """Zero-phase filtering along axis 0 of `x`: scipy.signal.filtfilt(b, a, x, axis=0,
    padtype="odd", padlen=padlen), in numpy (odd extension, the steady state of a step
    as the initial state of each pass, forward then backward)."""
    import numpy as np

    b, a = np.asarray(b, float) / a[0], np.asarray(a, float) / a[0]
    n = len(a) - 1
    if padlen > 0:
        ext = np.concatenate(
            (2 * x[0] - x[padlen:0:-1], x, 2 * x[-1] - x[-2 : -(padlen + 2) : -1]), axis=0
        )
    else:
        ext = x
    # lfilter_zi: the state a unit step settles to, (I - A^T) zi = b[1:] - a[1:] b[0].
    companion = np.zeros((n, n))
    companion[0, :] = -a[1:]
    companion[1:, :-1] += np.eye(n - 1)
    zi = np.linalg.solve(np.eye(n) - companion.T, b[1:] - a[1:] * b[0])
    shape = (n,) + (1,) * (x.ndim - 1)
    y = _lfilter(b, a, ext, zi.reshape(shape) * ext[0])
    y = _lfilter(b, a, y[::-1], zi.reshape(shape) * y[-1])[::-1]
    return y[padlen : len(y) - padlen] if padlen > 0 else y


def lowpass(world, image, fps: float, cutoff_hz: float):
    """Zero-phase Butterworth (module doc, step 5), in place. Returns the cut-off used."""
    import numpy as np

    n = world.shape[0]
    cutoff = min(cutoff_hz, MAX_CUTOFF_OF_NYQUIST * fps / 2.0)
    b, a = butter_lowpass(FILTER_ORDER, cutoff / (fps / 2.0))
    padlen = min(3 * max(len(a), len(b)), n - 1)
    if n >= 2:
        for arr in (world, image):
            flat = arr.reshape(n, -1)
            flat[:] = filtfilt_odd(b, a, flat, padlen)
    assert np.isfinite(world).all() and np.isfinite(image).all()
    return cutoff


def write_atomic(path: Path, text: str) -> None:
    """Write beside `path` under a temporary name, then rename: never a partial file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def extract(video: Path, args) -> tuple[dict, dict]:
    """The landmark document and the timings (s) of one video."""
    import numpy as np

    timings = {}
    t0 = time.perf_counter()
    frames, fps, (w, h) = decode(video)
    timings["decode_s"] = time.perf_counter() - t0
    with quiet_stderr():
        import mediapipe

    settings = {
        "static_image_mode": False,
        "model_complexity": MODEL_COMPLEXITY,
        "smooth_landmarks": False,
        "enable_segmentation": False,
        "min_detection_confidence": 0.5,
        "min_tracking_confidence": 0.5,
    }
    t0, c0 = time.perf_counter(), time.process_time()
    world, image, vis, detected, recovered, first_s = estimate(frames, MODEL_COMPLEXITY, settings, args.min_visibility)
    timings["estimate_s"] = time.perf_counter() - t0
    timings["estimate_first_frame_s"] = first_s
    # CPU time of all the process's threads: the pose's cost whatever else the machine runs.
    timings["estimate_cpu_s"] = time.process_time() - c0
    n = len(frames)
    low, leg_vis = fill(world, image, vis, detected, args.min_visibility, args.max_gap)
    cutoff = lowpass(world, image, fps, args.cutoff_hz)
    doc = {
        "format": FORMAT,
        "source": {"file": video.name, "sha256": sha256_of(video), "bytes": video.stat().st_size},
        "video": {"fps": fps, "width": w, "height": h, "frame_count": n},
        "estimator": {
            "name": "mediapipe.solutions.pose (BlazePose GHUM 3D)",
            "version": mediapipe.__version__,
            "settings": settings,
        },
        "axes": {
            "world": "m; origin half-way between the hips; camera axes: x right, y down, z away from the camera",
            "image": "px; origin at the top-left corner of the frame; x right, y down",
            "sides": "left/right are the person's own",
        },
        "filter": {
            "kind": "butterworth-zero-phase",
            "order": FILTER_ORDER,
            "cutoff_hz": round(cutoff, 6),
            "passes": "forward-backward (scipy.signal.filtfilt, odd padding)",
            "applied_to": ["world", "image"],
        },
        "fill": {
            "judged_on": JUDGED_LANDMARKS,
            "min_mean_visibility": args.min_visibility,
            "max_gap_frames": args.max_gap,
            "method": "linear interpolation between the good frames either side; the nearest good frame at the ends",
        },
        "summary": {
            "detected_frames": int(detected.sum()),
            "recovered_frames": [int(i) for i in np.flatnonzero(recovered)],
            "filled_frames": [int(i) for i in np.flatnonzero(low)],
            "mean_judged_visibility": round(float(leg_vis.mean()), 4),
            "min_judged_visibility": round(float(leg_vis.min()), 4),
        },
        "landmark_names": LANDMARK_NAMES,
        "frames": [
            {
                "index": i,
                "t_s": round(i / fps, 6),
                "detected": bool(detected[i]),
                "recovered": bool(recovered[i]),
                "filled": bool(low[i]),
                "world": [[round(float(c), 5) for c in p] for p in world[i]],
                "image": [[round(float(c), 2) for c in p] for p in image[i]],
                "visibility": [round(float(v), 4) for v in vis[i]],
            }
            for i in range(n)
        ],
    }
    return doc, timings


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("video", type=Path, help="the video file (anything FFmpeg decodes: mp4, avi, ...)")
    p.add_argument("--out", type=Path, required=True, help="the landmark file to write (JSON)")
    p.add_argument("--min-visibility", type=float, default=DEFAULT_MIN_VISIBILITY)
    p.add_argument("--max-gap", type=int, default=DEFAULT_MAX_GAP, help="most consecutive frames filled")
    p.add_argument("--cutoff-hz", type=float, default=DEFAULT_CUTOFF_HZ)
    p.add_argument("--json", action="store_true", help="print the summary and timings as JSON")
    args = p.parse_args(argv)
    if not (0.0 <= args.min_visibility <= 1.0) or args.max_gap < 0 or not (args.cutoff_hz > 0.0):
        print("extract_pose: --min-visibility in [0, 1], --max-gap >= 0, --cutoff-hz > 0", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        doc, timings = extract(args.video, args)
        write_atomic(args.out, json.dumps(doc, separators=(",", ":")) + "\n")
    except Refusal as e:
        print(f"extract_pose: {args.video}: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"extract_pose: {e.filename or args.out}: {e.strerror or e}", file=sys.stderr)
        return 1
    except Exception as e:  # one line, never a traceback: the caller shows it to the user
        print(f"extract_pose: {args.video}: internal error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    total = time.perf_counter() - t0
    n = doc["video"]["frame_count"]
    s = doc["summary"]
    summary = {
        "out": str(args.out),
        "frames": n,
        "fps": doc["video"]["fps"],
        "detected_frames": s["detected_frames"],
        "recovered_frames": s["recovered_frames"],
        "filled_frames": s["filled_frames"],
        "mean_judged_visibility": s["mean_judged_visibility"],
        "decode_s": round(timings["decode_s"], 4),
        "estimate_s": round(timings["estimate_s"], 4),
        "estimate_frames_per_s": round(n / timings["estimate_s"], 2),
        # The model's rate once loaded: the frames after the first over their time.
        "estimate_first_frame_s": round(timings["estimate_first_frame_s"], 4),
        "estimate_steady_frames_per_s": (
            round((n - 1) / (timings["estimate_s"] - timings["estimate_first_frame_s"]), 2) if n > 1 else None
        ),
        "estimate_cpu_s": round(timings["estimate_cpu_s"], 4),
        "total_s": round(total, 4),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{args.out}: {n} frames ({doc['video']['width']}x{doc['video']['height']}, {doc['video']['fps']:.2f} fps), "
            f"person in {s['detected_frames']}, filled {len(s['filled_frames'])}, mean trunk/leg visibility "
            f"{s['mean_judged_visibility']:.2f}; pose {summary['estimate_frames_per_s']:.1f} frames/s "
            f"({summary['estimate_steady_frames_per_s'] or 0:.1f} after the first, which loads the model), total {total:.2f} s"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
