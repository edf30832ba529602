"""The policy contract as the Rust runtime states it (``marta policy contract``)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = REPO / "firmware-config" / "marta.toml"
# The DeepMimic kick retargeted to Marta: the reference of the first shipped policies, and the
# contract's default (``marta policy contract`` without ``--reference``, ``--restamp``).
DEFAULT_REFERENCE = REPO / "sim" / "data" / "motion" / "kick_ref.json"
# The training default (``marta-train``, ``marta-export --prior-only``): the thesis's clip,
# 6_freekick, retargeted from the video by the balanced retarget (sim/data/motion/README.md).
VIDEO_REFERENCE = REPO / "sim" / "data" / "motion" / "6_freekick_ref.json"


def marta_binary() -> list[str]:
    """The ``marta`` command: ``$MARTA_BIN``, a built one in ``target/``, or ``cargo run``."""
    env = os.environ.get("MARTA_BIN")
    if env:
        return [env]
    for profile in ("release", "debug"):
        p = REPO / "target" / profile / "marta"
        if p.is_file() and os.access(p, os.X_OK):
            return [str(p)]
    if shutil.which("marta"):
        return ["marta"]
    return ["cargo", "run", "--quiet", "--release", "-p", "marta-cli", "--manifest-path", str(REPO / "Cargo.toml"), "--"]


def run_marta(*args: str) -> str:
    """Run ``marta ARGS`` and return its stdout; raise with its stderr on failure."""
    cmd = marta_binary() + list(args)
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({p.returncode}): {p.stderr.strip()}")
    return p.stdout


@dataclass
class Contract:
    """What an exported actor must carry and how its input is laid out."""

    metadata: dict[str, str]
    obs_size: int
    action_size: int
    obs_layout: list[tuple[str, int]]
    action_centre: list[float]
    action_half_range: list[float]

    @property
    def rate_hz(self) -> float:
        return 1.0 / float(self.metadata["marta.control_period_s"])

    @property
    def clip_duration_s(self) -> float:
        return float(self.metadata["marta.clip_duration_s"])

    def offset(self, name: str) -> int:
        """Offset of an observation field (e.g. ``phase``)."""
        off = 0
        for n, size in self.obs_layout:
            if n == name:
                return off
            off += size
        raise KeyError(f"the observation has no field {name!r}: {[n for n, _ in self.obs_layout]}")

    @staticmethod
    def query(
        rate_hz: float,
        reference: Path | None = DEFAULT_REFERENCE,
        config: Path = DEFAULT_CONFIG,
        start_pose: str = "clip",
        trained_stand_s: float | None = None,
    ) -> "Contract":
        """The contract at a rate, for a reference clip; ``start_pose`` ``clip`` (its first
        frame) or ``neutral``; ``trained_stand_s`` the stand after one pass that training's
        episodes end with (``None``: a looping clip)."""
        args = ["policy", "contract", "--config", str(config), "--rate", repr(float(rate_hz))]
        if trained_stand_s is not None:
            args += ["--trained-stand", repr(float(trained_stand_s))]
        if reference is not None:
            args += ["--reference", str(reference), "--start-pose", start_pose]
        d = json.loads(run_marta(*args))
        return Contract(
            metadata=dict(d["metadata"]),
            obs_size=int(d["obs_size"]),
            action_size=int(d["action_size"]),
            obs_layout=[(f["name"], int(f["size"])) for f in d["obs_layout"]],
            action_centre=[float(v) for v in d["action_centre_rad"]],
            action_half_range=[float(v) for v in d["action_half_range_rad"]],
        )
