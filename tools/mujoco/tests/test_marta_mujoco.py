"""The MuJoCo world of `marta eval --engine mujoco` (tools/mujoco/marta_mujoco.py), run from
the MuJoCo environment .venv-mujoco (scripts/test.sh: `.venv-mujoco/bin/python -m pytest`).

What is checked is physics any model of Marta must get right, from the URDF, the toml and
the datasheets, never a figure read off this engine and pasted back: it stands, it weighs
what the URDF says, its pads carry that weight where the toml puts them, a servo reaches its
goal at the speed its datasheet allows, a rolled ball stops where its rolling resistance
says, and the wire refuses bad requests in one line.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

import marta_mujoco as mm  # noqa: E402

ROOT = HERE.parents[2]
CONFIG = ROOT / "firmware-config" / "marta.toml"


@pytest.fixture(scope="module")
def model():
    return mm.Model(config_path=CONFIG)


def urdf_mass() -> float:
    import xml.etree.ElementTree as ET

    robot = ET.parse(ROOT / "firmware-config" / "urdf" / "marta.urdf").getroot()
    return sum(float(link.find("inertial/mass").get("value")) for link in robot.findall("link")
               if link.find("inertial/mass") is not None)


def stand(world, seconds):
    world.enable(True)
    z = []
    for k in range(1, int(seconds * 100) + 1):
        world.step_until(k * 10_000_000)
        z.append(float(world.d.qpos[2]))
    return np.array(z)


def test_it_stands_and_its_pads_carry_its_weight(model):
    world = mm.World(model)
    world.reset({"seed": 1})
    z0 = float(world.d.qpos[2])
    z = stand(world, 5.0)
    assert z0 - z.min() < 0.005, (z0, z.min())
    r = world.read()
    feet = np.array(r["feet"])
    weight = urdf_mass() * mm.GRAVITY
    assert abs(feet.sum() - weight) < 0.03 * weight, (feet.sum(), weight)
    # Both feet, about evenly (a symmetric stance), and every heel and ball pad loaded.
    assert abs(feet[0].sum() - feet[1].sum()) < 0.2 * weight, feet
    assert (feet[:, :6] > 0.5).all(), feet
    # The UM7 at rest: +g up in its axes, level, no rotation.
    imu = r["imu"]
    assert abs(imu["specific_force_m_s2"][2] - mm.GRAVITY) < 0.2, imu
    w, x, y, zq = imu["orientation_wxyz"]
    tilt = math.degrees(2 * math.asin(min(1.0, math.hypot(x, y))))
    assert tilt < 1.0, imu


def test_a_servo_moves_at_most_at_its_no_load_speed_and_reaches_its_goal():
    """Gravity off (the robot floats, nothing loads the joint): the AX-12 neck yaw, a step
    of 30 degrees. Its own model: gravity is a model setting."""
    model = mm.Model(config_path=CONFIG)
    world = mm.World(model)
    world.reset({"seed": 2})
    world.m.opt.gravity[:] = 0.0
    j = [s["name"] for s in model.servo].index("NeckYaw")
    goal = np.array([s["neutral"] for s in model.servo])
    goal[j] += math.radians(30)
    world.enable(True)
    world.write(goal.tolist())
    peak = 0.0
    for k in range(1, 101):  # 1 s
        world.step_until(k * 10_000_000)
        peak = max(peak, abs(float(world._w()[j])))
    w0 = world.w0[j]
    assert peak <= 1.02 * w0, (peak, w0)
    assert peak > 0.5 * w0, (peak, w0)
    q = float(world._q()[j])
    # Within the compliance margin plus a tick or two of the goal.
    tick = 1.0 / world.tpr[j]
    assert abs(q - goal[j]) < 4 * tick, (q, goal[j])


def test_a_ball_rolled_at_1_m_s_stops_where_its_rolling_resistance_says(model):
    world = mm.World(model)
    world.reset({"seed": 3})
    d = world.d
    a = model.ball_qadr
    v = model.ball_vadr
    d.qpos[a:a + 3] = [2.0, 3.0, mm.BALL_RADIUS_M]
    d.qvel[v:v + 6] = [1.0, 0, 0, 0, 1.0 / mm.BALL_RADIUS_M, 0]  # rolling, no slip
    world.mj.mj_forward(world.m, d)
    x0 = float(d.qpos[a])
    for k in range(1, 501):  # 5 s
        world.step_until(k * 10_000_000)
    travel = float(d.qpos[a]) - x0
    # A thin shell with c_rr: a = c_rr g / (1 + 2/3); stops after v^2 / (2 a).
    expected = 1.0 / (2 * mm.BALL_C_RR * mm.GRAVITY / (5.0 / 3.0))
    assert abs(travel - expected) < 0.15 * expected, (travel, expected)
    assert abs(float(d.qvel[v])) < 0.02


def test_the_randomisation_draw_is_applied_and_undone(model):
    world = mm.World(model)
    n = len(model.servo)
    draw = {
        "stall_torque_scale": [0.9] * n, "no_load_speed_scale": [1.1] * n, "gain_scale": [1.2] * n,
        "armature_scale": [0.5] * n, "link_mass_scale": [1.05] * len(model.links), "ground_friction": 0.6,
        "command_latency": True, "imu_accel_bias_m_s2": [0.1, 0, 0], "imu_gyro_bias_rad_s": [0, 0, 0.01],
        "imu_noise_scale": 2.0, "ball_mass_kg": 0.41, "ball_restitution": 0.6, "ball_rolling_resistance": 0.15,
    }
    mass0 = float(world.m.body_mass.sum())
    world.reset({"seed": 4, "randomization": draw})
    robot_mass = mass0 - mm.BALL_MASS_KG
    assert abs(float(world.m.body_mass.sum()) - (1.05 * robot_mass + 0.41)) < 1e-9
    assert abs(world.m.geom_friction[model.floor, 0] - 0.6) < 1e-12
    # One cycle of latency: the first write is held back.
    goal0 = world.goal_ticks.copy()
    world.write([0.1] * n)
    assert (world.goal_ticks == goal0).all()
    world.write([0.0] * n)
    assert not (world.goal_ticks == goal0).all()
    world.reset({"seed": 4})
    assert abs(float(world.m.body_mass.sum()) - mass0) < 1e-9
    assert not world.latency


def test_the_same_seed_gives_the_same_episode(model):
    def run():
        w = mm.World(model)
        w.reset({"seed": 7})
        stand(w, 0.5)
        return w.read()

    assert run() == run()


def run_server(lines: list[str]) -> list[dict]:
    p = subprocess.run(
        [sys.executable, str(HERE.parent / "marta_mujoco.py"), "serve", "--config", str(CONFIG)],
        input="".join(line + "\n" for line in lines), capture_output=True, text=True, timeout=120,
    )
    assert p.returncode == 0, p.stderr
    return [json.loads(x) for x in p.stdout.splitlines()]


def test_the_wire_refuses_bad_requests_in_one_line_and_goes_on():
    out = run_server([
        json.dumps({"op": "reset", "seed": 0}),
        json.dumps({"op": "fly"}),
        json.dumps({"op": "write", "q": [0.0, 1.0]}),
        json.dumps({"op": "gains", "p": [255] * 25, "d": [0] * 25}),
        "not json",
        json.dumps({"op": "reset", "links": ["pelvis", "wing"]}),
        json.dumps({"op": "step_until", "t_ns": 5_000_000}),
        json.dumps({"op": "quit"}),
    ])
    hello, reset, fly, write, gains, garbage, links, step, bye = out
    assert hello["ok"] and hello["engine"] == "mujoco"
    assert reset["ok"] and reset["dt_ns"] == 1_000_000
    assert not fly["ok"] and "fly" in fly["error"]
    assert not write["ok"] and "2 goals for 25 joints" in write["error"]
    assert not gains["ok"] and "out of 1..254" in gains["error"] and "LeftLegYaw" in gains["error"]
    assert not garbage["ok"]
    assert not links["ok"] and "wing" in links["error"]
    assert step["ok"] and step["t_ns"] == 5_000_000
    assert bye["ok"]
    for a in out:
        assert "\n" not in a.get("error", "")


def test_a_bad_config_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "marta.toml"
    cfg = tomllib.loads(CONFIG.read_text())
    text = CONFIG.read_text().replace('servo = "AX-12"', 'servo = "AX-18"', 1)
    assert text != CONFIG.read_text() and cfg
    bad.write_text(text)
    (tmp_path / "urdf").symlink_to(ROOT / "firmware-config" / "urdf")
    p = subprocess.run([sys.executable, str(HERE.parent / "marta_mujoco.py"), "check", "--config", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "AX-18" in lines[0], p.stderr


def test_a_ball_dropped_from_2_m_rebounds_within_fifas_band(model):
    """FIFA's turf test: a ball dropped from 2 m rebounds 0.60-0.85 m."""
    world = mm.World(model)
    world.reset({"seed": 5})
    d, a, v = world.d, model.ball_qadr, model.ball_vadr
    d.qpos[a:a + 3] = [3.0, -3.0, 2.0 + mm.BALL_RADIUS_M]
    d.qvel[v:v + 6] = 0.0
    peak, landed = 0.0, False
    for k in range(1, 3001):
        world.step_until(k * 1_000_000)
        z, vz = float(d.qpos[a + 2]) - mm.BALL_RADIUS_M, float(d.qvel[v + 2])
        landed |= vz > 0
        if landed:
            peak = max(peak, z)
            if vz < 0:
                break
    assert 0.60 <= peak <= 0.85, peak
