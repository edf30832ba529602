#!/usr/bin/env python3
"""Marta in MuJoCo: the second physics engine of ``marta eval --engine mujoco``.

The model is generated from ``firmware-config/urdf/marta.urdf`` and
``firmware-config/marta.toml`` alone (and the datasheets cited below); it shares no
physics code with ``sim/`` (rapier). It is a second opinion on the physics, not a
second training target: nothing here is tuned to make a kick stand.

``marta eval --engine mujoco`` runs this file as a server, one process per evaluation
thread, and drives it through the runtime's own control loop (the same ramp, kick,
settle, hold, guard, observation builder and policy runner as every other robot): the
Rust side (``sim/src/eval/mujoco.rs``) implements the hardware boundary by sending one
JSON line per call on stdin and reading one JSON line back on stdout::

    {"op": "reset", "seed": S, "ball_offset_m": [x, y, z], "torque_scale": k,
     "randomization": {...} | null, "links": [names], "push": {...} | null}
    {"op": "write", "q": [25 goal angles, rad]}
    {"op": "enable", "on": true}
    {"op": "gains", "p": [25], "d": [25]}
    {"op": "step_until", "t_ns": T}
    {"op": "read"}
    {"op": "quit"}

Every answer is ``{"ok": true, ...}`` or ``{"ok": false, "error": "one line"}``.
``python3 tools/mujoco/marta_mujoco.py check`` builds the model, stands it for 2 s and
prints a summary (``--save-xml F`` keeps the generated MJCF); ``card`` prints the physics
card of the README's engine table (30 s stance, a knee step, a ball rolled at 1 m/s, a ball
dropped from 2 m).

Modelling choices (the README's engine table compares the two engines on them):

* **Bodies**: MuJoCo's URDF importer, one body per link, the URDF's collision geoms and
  inertias; a free joint on the pelvis. Joint ``armature`` is the servo's reflected rotor
  inertia (an estimate: 0.005 kg m^2 MX-64, 0.001 kg m^2 AX-12, the gear ratio squared
  times the coreless motor's rotor), applied in joint space (rapier adds it to the links).
* **Feet**: each foot stands on the seven pressure pads of ``marta.toml``'s
  ``[[foot_boards]]``, at the positions the toml gives, on the sole plane: square pads of
  ``PAD_HALF_SIDE_M`` (the FlexiForce A201's 9.53 mm sensing disc under a 12 mm puck) and
  ``PAD_THICKNESS_M`` thick; the sole box is shortened by that thickness, so only the pads
  touch a flat floor. A pad's reading is the sum of the normal forces of its contacts.
* **Contacts**: MuJoCo's soft contacts with its default ``solref`` (0.02 s, damping ratio
  1) and ``solimp``, elliptic friction cones, ``condim`` 3 on the robot; friction 0.9 robot
  on turf (MuJoCo combines a pair by the larger coefficient, so robot and floor both carry
  it); the left leg collides with the right, every robot geom with the floor and the
  ball, nothing else.
* **Servo** (computed here at every 1 ms physics step, applied as a joint torque): the
  position controller of the ROBOTIS e-manual and the DC motor's torque-speed line::

      MX-64 (Protocol 1.0 registers): duty = (Kp e + Ki sum(e dt) + Kd de/dt) / 1023,
          Kp = P / 8, Ki = I * 1000 / 2048, Kd = D * 4 / 1000, e in encoder ticks
      AX-12 (compliance): duty = sign(e) max(|e| - margin, 0) / slope
      tau = clamp(k (clamp(duty, -1, 1) w0 - w), -tau_stall, tau_stall), k = tau_stall / w0

  ``e`` is the goal (quantised to ticks, clamped to the angle limits) minus the
  encoder (4096 ticks a turn MX-64, 1024 per 300 deg AX-12). **What the D term acts on**
  is not published for the MX-64 firmware; the default (``d_term = "error"``) is the
  derivative of the error ``e`` over the controller's period ``d_interval_s`` (1 ms: a
  change of goal kicks the D term, as a textbook PID on the error does). ``"position"``
  takes the derivative of the measured position instead (no kick on a goal step) and
  ``d_interval_s`` can be longer (a firmware that differences its encoder every 10 ms):
  both are options of the world (``--d-term``, ``--d-interval-ms``),
  because a kick that stands under only one reading of the D register is a bet on the
  firmware. Stall torque and no-load speed: the datasheets at the bus's supply voltage
  (MX-64: 6.0 N m / 63 rpm at 12 V, 7.3 N m / 78 rpm at 14.8 V, linear between; AX-12:
  1.5 N m / 59 rpm at 12 V, proportional below). Torque off: passive gear damping 0.05
  N m s/rad and 0.2 N m of back-drive friction (estimates).
* **Sensors**: joint positions are the encoder (quantised); velocities the Present Speed
  register (0.114 rpm MX-64, 0.111 rpm AX-12); load the mean applied torque since the last
  read. Each device samples on its own clock, offset from the control loop's by a random
  phase per episode (a real UM7 and foot board are not synchronised to the NUC), and a
  read returns its latest sample (the contract's ``sensor_sampling = "latest"``): the UM7
  (at ``[imu]``'s link, position and mounting) at its ``rate_hz``, specific force and rate
  from MuJoCo's accelerometer and gyro sensors, the orientation an instant value plus
  noise; the foot boards at the rate the runtime states (``FOOT_BOARD_RATE_HZ``, sent with
  each reset), each pad the sum of its contacts' normal forces. White noise, drawn with
  each sample (estimates from the UM7 datasheet's noise densities over a 75 Hz band):
  0.035 m/s^2, 0.0025 rad/s, 0.2 deg of orientation; 0.05 N a pad, never negative.
* **Ball**: a size-5 ball, radius 0.11 m, 0.45 kg, a thin shell (I = 2/3 m r^2); rolling
  resistance as MuJoCo's rolling friction (``condim`` 6) with coefficient ``c_rr r``: c_rr
  0.117 (the FIFA turf ball-roll test's 8.5 m mid-range); sliding friction 0.6; its contacts
  softened to a restitution of about 0.6 (``BALL_SOLREF``: a 2 m drop rebounds 0.71 m, the
  middle of FIFA's 0.60-0.85 m band; MuJoCo's default contact gives 5 mm).
* **Randomisation** (``marta eval --engine mujoco --randomize``): the same per-episode
  draw as rapier's (the same seed gives the same numbers): stall torque, no-load speed
  and PID gain scales per servo, armature scale, link masses, floor friction, one cycle of
  command latency, IMU biases and noise scale, ball mass and rolling resistance (not the
  ball's restitution: its contact stays at ``BALL_SOLREF``).
* **Pushes**: ``push = {"t_s", "impulse_n_s", "direction_rad"}`` applies a horizontal
  force of ``impulse / 1 ms`` to the torso's centre of mass for the one physics step
  that starts at ``t_s``.

Everything is at a 1 ms time step with MuJoCo's Euler integrator (the joints' passive
damping implicit); the servo torque, its back-EMF term included, is explicit.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
import tempfile
import tomllib
import xml.etree.ElementTree as ET

try:
    import numpy as np
except ImportError:  # main() says what to do, in one line
    np = None

HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[1]
DEFAULT_CONFIG = REPO / "firmware-config" / "marta.toml"

TIMESTEP_S = 0.001
GRAVITY = 9.81
ROBOT_FRICTION = 0.9
BALL_RADIUS_M = 0.11
BALL_MASS_KG = 0.45
BALL_FRICTION = 0.6
BALL_C_RR = 0.117
# The ball's contact (its priority makes it every ball contact's): a 10 ms time constant
# and the damping ratio that rebounds a ball dropped from 2 m by 0.71 m (restitution 0.6,
# the middle of FIFA's 0.60-0.85 m band; `card` measures it).
BALL_SOLREF = "0.01 0.22"
PAD_THICKNESS_M = 0.004
PAD_HALF_SIDE_M = 0.006
ARMATURE = {"MX-64": 0.005, "AX-12": 0.001}
FULL_DUTY_COUNTS = 1023.0
TORQUE_OFF_DAMPING = 0.05
TORQUE_OFF_FRICTION_NM = 0.2
SPEED_UNIT_RPM = {"MX-64": 0.114, "AX-12": 0.111}
TICKS = {"MX-64": (4096, 2 * math.pi), "AX-12": (1024, math.radians(300.0))}
RPM = 2 * math.pi / 60
IMU_ACCEL_STD = 0.035
IMU_GYRO_STD = 0.0025
IMU_ORIENT_STD_RAD = math.radians(0.2)
PAD_NOISE_STD_N = 0.05

# contype / conaffinity: upper body only with floor and ball, each leg also with the other.
CONTACT_BITS = {"env": (1, 1 | 2 | 4 | 8), "upper": (2, 0), "left": (4, 8), "right": (8, 4)}


class WorldError(ValueError):
    """A problem with the model or a request, in one line."""


def motor_at(servo: str, volts: float) -> tuple[float, float]:
    """(stall torque N m, no-load speed rad/s) from the datasheet at `volts`."""
    if servo == "MX-64":
        if not 10.0 <= volts <= 14.8:
            raise WorldError(f"MX-64 at {volts} V is outside 10..14.8 V")
        t = (volts - 12.0) / (14.8 - 12.0)
        return 6.0 + t * (7.3 - 6.0), (63.0 + t * (78.0 - 63.0)) * RPM
    if servo == "AX-12":
        if not 9.0 <= volts <= 12.0:
            raise WorldError(f"AX-12 at {volts} V is outside 9..12 V")
        k = volts / 12.0
        return 1.5 * k, 59.0 * RPM * k
    raise WorldError(f"unknown servo model {servo!r}")


def fmt(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def rpy_quat(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = (math.cos(r / 2), math.sin(r / 2), math.cos(p / 2), math.sin(p / 2),
                              math.cos(y / 2), math.sin(y / 2))
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class Mjcf:
    """MuJoCo's import of a URDF as editable MJCF, and the edits every Marta model in MuJoCo
    makes to it (this world's and ``scripts/bench_mujoco.py``'s): collision geoms named
    ``<link>__c<i>`` (the URDF's repeat: ``sole``), one body per link (no static fusing),
    visuals dropped. ``retry_balanced`` retries a refused import with ``balanceinertia``."""

    def __init__(self, mujoco, urdf_path, retry_balanced=False):
        robot = ET.parse(urdf_path).getroot()
        self.links = [link.get("name") for link in robot.findall("link")]
        self.soles = set()
        for link in robot.findall("link"):
            for i, c in enumerate(link.findall("collision")):
                name = f"{link.get('name')}__c{i}"
                if c.get("name") == "sole":
                    self.soles.add(name)
                c.set("name", name)
        ext = ET.Element("mujoco")
        compiler = ET.SubElement(ext, "compiler", discardvisual="true", fusestatic="false")
        robot.insert(0, ext)
        try:
            self.bare = mujoco.MjModel.from_xml_string(ET.tostring(robot, encoding="unicode"))
        except ValueError as e:
            if not retry_balanced:
                raise WorldError(f"{urdf_path}: MuJoCo's URDF import failed: {e}") from None
            print(f"URDF import failed ({e}); retrying with balanceinertia", file=sys.stderr)
            compiler.set("balanceinertia", "true")
            self.bare = mujoco.MjModel.from_xml_string(ET.tostring(robot, encoding="unicode"))
        with tempfile.TemporaryDirectory() as tmp:
            p = os.path.join(tmp, "marta.xml")
            mujoco.mj_saveLastXML(p, self.bare)
            self.root = ET.fromstring(pathlib.Path(p).read_text())
        self.world = self.root.find("worldbody")
        self.bodies = {b.get("name"): b for b in self.world.iter("body")}
        self.joints = {j.get("name"): j for j in self.world.iter("joint")}
        self.geoms = {g.get("name"): g for g in self.world.iter("geom")}
        self.parent_of = {child: b for b in self.world.iter("body") for child in b}
        self.pelvis = self.world.find("body")
        if self.pelvis is None or len(self.world.findall("body")) != 1:
            raise WorldError(f"{urdf_path}: expected one root link")
        self.urdf_path = urdf_path

    def check_joints(self, joints):
        """The URDF has exactly the joints of marta.toml's ``[[joints]]``."""
        missing = [j["name"] for j in joints if j["name"] not in self.joints]
        if missing or len(self.joints) != len(joints):
            raise WorldError(f"{self.urdf_path}: joints differ from marta.toml's (missing {missing})")

    def set_contacts(self, friction):
        """Contact groups by subtree (below LeftLegYaw / RightLegYaw: each leg also collides
        with the other; the upper body only with the floor and the ball) and the robot's
        friction on every geom. Returns the two legs' body names."""
        def subtree(joint_name):
            return {b.get("name") for b in self.parent_of[self.joints[joint_name]].iter("body")}

        self.left, self.right = subtree("LeftLegYaw"), subtree("RightLegYaw")
        for b in self.world.iter("body"):
            name = b.get("name")
            group = "left" if name in self.left else "right" if name in self.right else "upper"
            for g in b.findall("geom"):
                ct, ca = CONTACT_BITS[group]
                g.set("contype", str(ct))
                g.set("conaffinity", str(ca))
                g.set("friction", f"{friction} 0.005 0.0001")
        return self.left, self.right

    def add_pads(self, foot_boards, friction):
        """The seven pads a foot of ``[[foot_boards]]``: each sole box shortened from below by
        ``PAD_THICKNESS_M``, the pads (``PAD_HALF_SIDE_M`` squares) in the gap where the toml
        puts them. Call after ``set_contacts``. Returns the pad geom names, ``[left, right]``."""
        sole_z = {}
        for name in self.soles:
            g = self.geoms[name]
            size = np.array([float(x) for x in g.get("size").split()])
            pos = np.array([float(x) for x in (g.get("pos") or "0 0 0").split()])
            if g.get("type") != "box" or g.get("quat") not in (None, "1 0 0 0"):
                raise WorldError(f"{self.urdf_path}: sole {name} is not an axis-aligned box")
            sole_z[self.parent_of[g].get("name")] = pos[2] - size[2]
            size[2] -= 0.5 * PAD_THICKNESS_M
            pos[2] += 0.5 * PAD_THICKNESS_M
            g.set("size", fmt(size))
            g.set("pos", fmt(pos))
        names = [[], []]
        for board in foot_boards:
            side = 0 if board["side"] == "left" else 1
            for s in board["sensors"]:
                x, y = s["position_m"]
                if s["link"] not in sole_z:
                    raise WorldError(f"pad {s['name']}: link {s['link']} has no sole box")
                ct, ca = CONTACT_BITS["left" if s["link"] in self.left else "right"]
                name = f"pad_{board['side']}_{s['name']}"
                ET.SubElement(
                    self.bodies[s["link"]], "geom", name=name, type="box",
                    size=fmt([PAD_HALF_SIDE_M, PAD_HALF_SIDE_M, 0.5 * PAD_THICKNESS_M]),
                    pos=fmt([x, y, sole_z[s["link"]] + 0.5 * PAD_THICKNESS_M]), mass="0",
                    contype=str(ct), conaffinity=str(ca), friction=f"{friction} 0.005 0.0001",
                )
                names[side].append(name)
        return names


def lowest_point(mujoco, model, data, geom_ids):
    """Lowest world z over the given geoms (box, sphere, cylinder, capsule)."""
    zmin = math.inf
    for g in geom_ids:
        t, s = model.geom_type[g], model.geom_size[g]
        r = data.geom_xmat[g].reshape(3, 3)[2]  # world z row: z = p_z + r . local
        if t == mujoco.mjtGeom.mjGEOM_BOX:
            ext = abs(r[0]) * s[0] + abs(r[1]) * s[1] + abs(r[2]) * s[2]
        elif t == mujoco.mjtGeom.mjGEOM_SPHERE:
            ext = s[0]
        elif t == mujoco.mjtGeom.mjGEOM_CYLINDER:
            ext = s[0] * math.sqrt(max(0.0, 1 - r[2] ** 2)) + s[1] * abs(r[2])
        elif t == mujoco.mjtGeom.mjGEOM_CAPSULE:
            ext = s[0] + s[1] * abs(r[2])
        else:
            raise WorldError(f"geom type {t} not handled")
        zmin = min(zmin, data.geom_xpos[g][2] - ext)
    return zmin


class Model:
    """The MJCF of the URDF and the toml, and what the world needs to know about it."""

    def __init__(self, urdf_path=None, config_path=DEFAULT_CONFIG):
        import mujoco

        self.mj = mujoco
        config_path = pathlib.Path(config_path)
        self.cfg = tomllib.loads(config_path.read_text())
        if urdf_path is None:  # the URDF the config names, relative to it
            urdf_path = config_path.parent / self.cfg["robot"]["urdf"]
        self.joints = self.cfg["joints"]
        volts = {b["name"]: b["supply_voltage_v"] for b in self.cfg["buses"]}
        mjcf = Mjcf(mujoco, urdf_path)
        mjcf.check_joints(self.joints)
        mjcf.set_contacts(ROBOT_FRICTION)
        self.pad_names = mjcf.add_pads(self.cfg["foot_boards"], ROBOT_FRICTION)
        self.links = mjcf.links
        root, world, bodies, jel, pelvis = mjcf.root, mjcf.world, mjcf.bodies, mjcf.joints, mjcf.pelvis

        # Joints: armature, no actuator (the servo torque is applied as qfrc_applied).
        self.servo = []
        for j in self.joints:
            tau, w0 = motor_at(j["servo"], volts[j["bus"]])
            e = jel[j["name"]]
            e.attrib.pop("actuatorfrcrange", None)
            e.set("armature", repr(ARMATURE[j["servo"]]))
            ticks, span = TICKS[j["servo"]]
            g = j["gains"]
            self.servo.append({
                "name": j["name"], "model": j["servo"], "tau_stall": tau, "w0": w0,
                "ticks_per_rad": ticks / span, "zero": j["zero_offset_ticks"], "dir": j["direction"],
                "lo": math.radians(j["min_deg"]), "hi": math.radians(j["max_deg"]),
                "neutral": math.radians(j["neutral_deg"]), "max_ticks": ticks - 1,
                "p": g.get("p", 0), "i": g.get("i", 0), "d": g.get("d", 0),
                "slope": g.get("compliance_slope", 0), "margin": g.get("compliance_margin", 0),
            })

        # IMU site and sensors.
        imu = self.cfg["imu"]
        if imu["link"] not in bodies:
            raise WorldError(f"[imu] link {imu['link']!r} is not a URDF link")
        q_mount = rpy_quat(*[math.radians(a) for a in imu.get("mounting_rpy_deg", [0, 0, 0])])
        self.imu_mount = q_mount
        ET.SubElement(bodies[imu["link"]], "site", name="imu", pos=fmt(imu["position_m"]), quat=fmt(q_mount))
        sensor = ET.SubElement(root, "sensor")
        ET.SubElement(sensor, "accelerometer", name="imu_acc", site="imu")
        ET.SubElement(sensor, "gyro", name="imu_gyro", site="imu")
        self.imu_rate_hz = float(imu["rate_hz"])
        self.imu_link = imu["link"]

        pelvis.insert(0, ET.Element("freejoint", name="root"))
        root.insert(1, ET.Element("option", timestep=repr(TIMESTEP_S), gravity=f"0 0 {-GRAVITY!r}",
                                  integrator="Euler", cone="elliptic"))
        ct, ca = CONTACT_BITS["env"]
        world.insert(0, ET.Element("geom", name="floor", type="plane", size="50 50 0.1",
                                   friction=f"{ROBOT_FRICTION} 0.005 0.0001", contype=str(ct), conaffinity=str(ca)))
        ball = ET.SubElement(world, "body", name="ball", pos=f"1 0 {BALL_RADIUS_M!r}")
        ET.SubElement(ball, "freejoint", name="ball")
        ET.SubElement(ball, "geom", name="ball", type="sphere", size=repr(BALL_RADIUS_M), mass=repr(BALL_MASS_KG),
                      shellinertia="true", condim="6", priority="1", solref=BALL_SOLREF,
                      friction=f"{BALL_FRICTION} 0.005 {BALL_C_RR * BALL_RADIUS_M!r}",
                      contype=str(ct), conaffinity=str(ca))
        self.xml = ET.tostring(root, encoding="unicode")
        try:
            self.model = mujoco.MjModel.from_xml_string(self.xml)
        except ValueError as e:
            raise WorldError(f"the generated MJCF does not compile: {e}") from None
        m = self.model
        ob = mujoco.mjtObj
        self.joint_qadr = np.array([m.jnt_qposadr[mujoco.mj_name2id(m, ob.mjOBJ_JOINT, j["name"])] for j in self.joints])
        self.joint_vadr = np.array([m.jnt_dofadr[mujoco.mj_name2id(m, ob.mjOBJ_JOINT, j["name"])] for j in self.joints])
        self.body_of = {n: mujoco.mj_name2id(m, ob.mjOBJ_BODY, n) for n in self.links}
        self.pad_ids = [[mujoco.mj_name2id(m, ob.mjOBJ_GEOM, n) for n in side] for side in self.pad_names]
        self.pad_index = {g: (s, k) for s, side in enumerate(self.pad_ids) for k, g in enumerate(side)}
        self.ball_geom = mujoco.mj_name2id(m, ob.mjOBJ_GEOM, "ball")
        self.ball_body = mujoco.mj_name2id(m, ob.mjOBJ_BODY, "ball")
        self.ball_qadr = m.jnt_qposadr[mujoco.mj_name2id(m, ob.mjOBJ_JOINT, "ball")]
        self.ball_vadr = m.jnt_dofadr[mujoco.mj_name2id(m, ob.mjOBJ_JOINT, "ball")]
        self.floor = mujoco.mj_name2id(m, ob.mjOBJ_GEOM, "floor")
        self.imu_site = mujoco.mj_name2id(m, ob.mjOBJ_SITE, "imu")
        self.acc_adr = m.sensor_adr[mujoco.mj_name2id(m, ob.mjOBJ_SENSOR, "imu_acc")]
        self.gyro_adr = m.sensor_adr[mujoco.mj_name2id(m, ob.mjOBJ_SENSOR, "imu_gyro")]
        # The right foot (RightAnkleRoll's child and below): the foot-ball distance's geoms.
        ankle_body = m.jnt_bodyid[mujoco.mj_name2id(m, ob.mjOBJ_JOINT, "RightAnkleRoll")]
        self.right_ankle_body = ankle_body
        foot = {b for b in range(m.nbody) if self._descends(b, ankle_body)}
        self.right_foot_geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] in foot]
        self.pristine = {
            "body_mass": m.body_mass.copy(), "body_inertia": m.body_inertia.copy(),
            "dof_armature": m.dof_armature.copy(), "geom_friction": m.geom_friction.copy(),
        }

    def _descends(self, b: int, ancestor: int) -> bool:
        while b > 0:
            if b == ancestor:
                return True
            b = self.model.body_parentid[b]
        return False


class World:
    """One episode at a time of the model: the robot's hardware boundary in MuJoCo."""

    def __init__(self, model: Model, d_term: str = "error", d_interval_s: float = TIMESTEP_S):
        mj = model.mj
        if d_term not in ("error", "position"):
            raise WorldError(f"d_term {d_term!r}: 'error' or 'position'")
        if not (TIMESTEP_S <= d_interval_s <= 0.1):
            raise WorldError(f"d_interval_s {d_interval_s}: 0.001 to 0.1 s")
        self.M = model
        self.m = model.model
        self.d = mj.MjData(self.m)
        self.mj = mj
        self.d_term = d_term
        self.d_every = max(1, round(d_interval_s / TIMESTEP_S))
        s = model.servo
        self.n = len(s)
        self.tpr = np.array([x["ticks_per_rad"] for x in s])
        self.zero = np.array([x["zero"] for x in s], dtype=float)
        self.dir = np.array([x["dir"] for x in s], dtype=float)
        self.lo = np.array([x["lo"] for x in s])
        self.hi = np.array([x["hi"] for x in s])
        self.max_ticks = np.array([x["max_ticks"] for x in s], dtype=float)
        self.is_mx = np.array([x["model"] == "MX-64" for x in s])
        self.slope = np.array([max(x["slope"], 1) for x in s], dtype=float)
        self.margin = np.array([x["margin"] for x in s], dtype=float)
        self.i_reg = np.array([x["i"] for x in s], dtype=float)
        self.speed_unit = np.array([SPEED_UNIT_RPM[x["model"]] * RPM for x in s])
        self.links_out = list(model.links)

    # -- helpers -------------------------------------------------------------------
    def ticks(self, q):
        """Encoder ticks of joint angles (the servo's own sense), rounded and clamped."""
        return np.clip(np.rint(self.zero + self.dir * q * self.tpr), 0, self.max_ticks)

    def from_ticks(self, t):
        return (t - self.zero) / (self.dir * self.tpr)

    def _q(self):
        return self.d.qpos[self.M.joint_qadr]

    def _w(self):
        return self.d.qvel[self.M.joint_vadr]

    # -- requests --------------------------------------------------------------------
    def reset(self, req: dict) -> dict:
        mj, m, M = self.mj, self.m, self.M
        rng = np.random.default_rng(int(req.get("seed", 0)) & 0xFFFFFFFFFFFFFFFF)
        r = req.get("randomization")
        torque_scale = float(req.get("torque_scale", 1.0))
        for k, v in M.pristine.items():
            getattr(m, k)[:] = v
        n = self.n
        one = np.ones(n)
        stall_s, speed_s, gain_s, arm_s = one, one, one, one
        self.latency = False
        accel_bias = gyro_bias = np.zeros(3)
        noise = 1.0
        ball_mass, c_rr = BALL_MASS_KG, BALL_C_RR
        friction = ROBOT_FRICTION
        if r is not None:
            stall_s = np.array(r["stall_torque_scale"], dtype=float)
            speed_s = np.array(r["no_load_speed_scale"], dtype=float)
            gain_s = np.array(r["gain_scale"], dtype=float)
            arm_s = np.array(r["armature_scale"], dtype=float)
            scales = r["link_mass_scale"]
            if len(scales) != len(M.links):
                raise WorldError(f"randomization: {len(scales)} link mass scales for {len(M.links)} links")
            for name, k in zip(M.links, scales):
                b = M.body_of[name]
                m.body_mass[b] *= k
                m.body_inertia[b] *= k
            friction = float(r["ground_friction"])
            self.latency = bool(r["command_latency"])
            accel_bias = np.array(r["imu_accel_bias_m_s2"], dtype=float)
            gyro_bias = np.array(r["imu_gyro_bias_rad_s"], dtype=float)
            noise = float(r["imu_noise_scale"])
            ball_mass = float(r["ball_mass_kg"])
            c_rr = float(r["ball_rolling_resistance"])
        m.dof_armature[M.joint_vadr] *= arm_s
        robot_geoms = [g for g in range(m.ngeom) if g not in (M.floor, M.ball_geom)]
        m.geom_friction[robot_geoms, 0] = friction
        m.geom_friction[M.floor, 0] = friction
        m.body_mass[M.ball_body] = ball_mass
        m.body_inertia[M.ball_body] = 2.0 / 3.0 * ball_mass * BALL_RADIUS_M**2
        m.geom_friction[M.ball_geom, 2] = c_rr * BALL_RADIUS_M
        self.tau_stall = np.array([x["tau_stall"] for x in M.servo]) * stall_s * torque_scale
        self.w0 = np.array([x["w0"] for x in M.servo]) * speed_s
        self.gain_scale = gain_s
        self.p_reg = np.array([x["p"] for x in M.servo], dtype=float)
        self.d_reg = np.array([x["d"] for x in M.servo], dtype=float)
        self.accel_bias, self.gyro_bias, self.noise = accel_bias, gyro_bias, noise
        self.rng = rng

        # Standing: neutral pose, the lowest pad corner on the floor, at rest.
        mj.mj_resetData(m, self.d)
        neutral = np.clip(np.array([x["neutral"] for x in M.servo]), self.lo, self.hi)
        self.d.qpos[M.joint_qadr] = neutral
        self.d.qpos[0:7] = [0, 0, 0, 1, 0, 0, 0]
        self.d.qpos[M.ball_qadr:M.ball_qadr + 7] = [5, 0, BALL_RADIUS_M, 1, 0, 0, 0]
        mj.mj_kinematics(m, self.d)
        lowest = lowest_point(mj, m, self.d, [g for side in M.pad_ids for g in side])
        self.d.qpos[2] = -lowest
        mj.mj_kinematics(m, self.d)
        ankle = self.d.xpos[M.right_ankle_body].copy()
        off = np.array(req.get("ball_offset_m", [0.3, 0.0, 0.0]), dtype=float)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise WorldError(f"ball_offset_m {req.get('ball_offset_m')!r}: three finite numbers")
        ball = ankle + off
        self.d.qpos[M.ball_qadr:M.ball_qadr + 3] = ball
        mj.mj_forward(m, self.d)

        self.goal_ticks = self.ticks(neutral)
        self.pending = None
        self.torque_on = np.zeros(n, dtype=bool)
        self.integral = np.zeros(n)
        self.prev = np.zeros(n)
        self.d_hold = np.zeros(n)
        self.steps = 0
        self.tau = np.zeros(n)
        self.tau_acc = np.zeros(n)
        self.acc_steps = 0
        # The UM7's clock: its own phase against the loop's.
        self.imu_period = 1.0 / M.imu_rate_hz
        self.imu_next = rng.uniform(0.0, self.imu_period)
        self.imu = self._noisy_imu(self._imu_sample())
        # The foot boards' clock (the rate the Rust side sends: FOOT_BOARD_RATE_HZ), its own
        # phase too.
        rate = float(req.get("foot_rate_hz", 200.0))
        if not (math.isfinite(rate) and 1.0 <= rate <= 1000.0):
            raise WorldError(f"foot_rate_hz {rate}: 1 to 1000 Hz")
        self.pad_period = 1.0 / rate
        self.pad_next = rng.uniform(0.0, self.pad_period)
        self.pads = self._noisy_pads(self._pad_forces())
        push = req.get("push")
        self.push = None
        if push is not None:
            j = float(push["impulse_n_s"])
            a = float(push["direction_rad"])
            t = float(push["t_s"])
            if not (math.isfinite(j) and math.isfinite(a) and math.isfinite(t) and t >= 0):
                raise WorldError(f"push {push!r}: finite impulse, direction and a time >= 0")
            self.push = (round(t / TIMESTEP_S), j * math.cos(a) / TIMESTEP_S, j * math.sin(a) / TIMESTEP_S)
        self.torso = M.body_of.get("torso")
        return {"ok": True, "t_ns": 0, "dt_ns": round(TIMESTEP_S * 1e9), "links": len(M.links),
                "ball_radius_m": BALL_RADIUS_M}

    def write(self, q) -> dict:
        q = np.array([math.nan if v is None else v for v in q], dtype=float)
        if q.shape != (self.n,):
            raise WorldError(f"write: {q.size} goals for {self.n} joints")
        apply = q
        if self.latency:
            apply, self.pending = self.pending, q
        if apply is not None:
            ok = np.isfinite(apply)
            goal = self.ticks(np.clip(np.where(ok, apply, 0.0), self.lo, self.hi))
            self.goal_ticks = np.where(ok, goal, self.goal_ticks)
        return {"ok": True}

    def enable(self, on: bool) -> dict:
        self.torque_on[:] = bool(on)
        return {"ok": True}

    def gains(self, p, d) -> dict:
        p, d = np.asarray(p, dtype=float), np.asarray(d, dtype=float)
        if p.shape != (self.n,) or d.shape != (self.n,):
            raise WorldError("gains: 25 P and 25 D registers")
        bad = self.is_mx & ((p < 1) | (p > 254) | (d < 0) | (d > 254))
        if bad.any():
            j = int(np.argmax(bad))
            raise WorldError(f"gains: {self.M.servo[j]['name']} P {p[j]} D {d[j]} out of 1..254 / 0..254")
        self.p_reg = np.where(self.is_mx, p, self.p_reg)
        self.d_reg = np.where(self.is_mx, d, self.d_reg)
        return {"ok": True}

    def _servo_torque(self) -> np.ndarray:
        q, w = self._q(), self._w()
        enc = self.ticks(q)
        e = self.goal_ticks - enc  # servo sense, ticks
        if self.d_term == "error":
            sig = e
        else:
            sig = -enc
        if self.steps % self.d_every == 0:
            self.d_hold = (sig - self.prev) / (self.d_every * TIMESTEP_S)
            self.prev = sig
        self.integral = np.clip(self.integral + e * TIMESTEP_S, -FULL_DUTY_COUNTS, FULL_DUTY_COUNTS)
        kp, ki, kd = self.p_reg / 8.0, self.i_reg * 1000.0 / 2048.0, self.d_reg * 4.0 / 1000.0
        mx = (kp * e + ki * self.integral + kd * self.d_hold) / FULL_DUTY_COUNTS
        ax = np.sign(e) * np.maximum(np.abs(e) - self.margin, 0.0) / self.slope
        duty = np.clip(np.where(self.is_mx, mx, ax) * self.gain_scale, -1.0, 1.0) * self.dir
        k = self.tau_stall / self.w0
        tau = np.clip(k * (duty * self.w0 - w), -self.tau_stall, self.tau_stall)
        off = -TORQUE_OFF_DAMPING * w - TORQUE_OFF_FRICTION_NM * np.tanh(w / 0.01)
        self.integral = np.where(self.torque_on, self.integral, 0.0)
        return np.where(self.torque_on, tau, off)

    def _imu_sample(self):
        mj, d, M = self.mj, self.d, self.M
        acc = d.sensordata[M.acc_adr:M.acc_adr + 3] + self.accel_bias
        gyro = d.sensordata[M.gyro_adr:M.gyro_adr + 3] + self.gyro_bias
        q = np.zeros(4)
        mj.mju_mat2Quat(q, d.site_xmat[M.imu_site])
        return acc.copy(), gyro.copy(), q

    def _noisy_pads(self, pads):
        return np.maximum(pads + self.rng.normal(0, PAD_NOISE_STD_N, pads.shape), 0.0)

    def _noisy_imu(self, sample):
        acc, gyro, q = sample
        rng, k = self.rng, self.noise
        acc = acc + rng.normal(0, IMU_ACCEL_STD * k, 3)
        gyro = gyro + rng.normal(0, IMU_GYRO_STD * k, 3)
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis) + 1e-12
        ang = rng.normal(0, IMU_ORIENT_STD_RAD * k)
        dq = np.concatenate([[math.cos(ang / 2)], math.sin(ang / 2) * axis])
        q = quat_mul(q, dq)
        return acc, gyro, q / np.linalg.norm(q)

    def step_until(self, t_ns: int) -> dict:
        mj, m, d = self.mj, self.m, self.d
        dt_ns = round(TIMESTEP_S * 1e9)
        while self.steps * dt_ns + dt_ns // 2 < t_ns:
            tau = self._servo_torque()
            d.qfrc_applied[:] = 0.0
            d.qfrc_applied[self.M.joint_vadr] = tau
            d.xfrc_applied[:] = 0.0
            if self.push is not None and self.steps == self.push[0] and self.torso is not None:
                d.xfrc_applied[self.torso, 0] = self.push[1]
                d.xfrc_applied[self.torso, 1] = self.push[2]
            mj.mj_step(m, d)
            self.steps += 1
            self.tau_acc += tau
            self.acc_steps += 1
            if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
                raise WorldError(f"the MuJoCo state became non-finite at {self.steps * TIMESTEP_S:.3f} s")
            t = self.steps * TIMESTEP_S
            if t + 1e-12 >= self.imu_next:
                mj.mj_rnePostConstraint(m, d)  # the accelerometer of this instant
                self.imu = self._noisy_imu(self._imu_sample())
                self.imu_next += self.imu_period
            if t + 1e-12 >= self.pad_next:
                self.pads = self._noisy_pads(self._pad_forces())
                self.pad_next += self.pad_period
        return {"ok": True, "t_ns": self.steps * dt_ns}

    def _pad_forces(self):
        mj, m, d = self.mj, self.m, self.d
        out = np.zeros((2, len(self.M.pad_ids[0])))
        index = self.M.pad_index
        f6 = np.zeros(6)
        for c in range(d.ncon):
            con = d.contact[c]
            for g in (con.geom1, con.geom2):
                if g in index:
                    mj.mj_contactForce(m, d, c, f6)
                    s, k = index[g]
                    out[s, k] += abs(f6[0])
        return out

    def read(self) -> dict:
        mj, m, d, M = self.mj, self.m, self.d, self.M
        q, w = self._q(), self._w()
        pos = self.from_ticks(self.ticks(q))
        vel = np.rint(w / self.speed_unit) * self.speed_unit
        load = self.tau_acc / self.acc_steps if self.acc_steps else np.zeros(self.n)
        self.tau_acc = np.zeros(self.n)
        self.acc_steps = 0
        acc, gyro, qi = self.imu
        pads = self.pads
        links = []
        for name in self.links_out:
            b = M.body_of[name]
            links.append([*d.xpos[b], *d.xquat[b]])
        ball = [*d.xpos[M.ball_body], *d.xquat[M.ball_body]]
        ball_vel = d.qvel[M.ball_vadr:M.ball_vadr + 3]
        fromto = np.zeros(6)
        dist = math.inf
        for g in M.right_foot_geoms:
            dist = min(dist, mj.mj_geomDistance(m, d, g, M.ball_geom, 10.0, fromto))
        return {
            "ok": True, "t_ns": self.steps * round(TIMESTEP_S * 1e9),
            "position_rad": pos.tolist(), "velocity_rad_s": vel.tolist(), "load_nm": load.tolist(),
            "torque_on": self.torque_on.tolist(),
            "imu": {"specific_force_m_s2": acc.tolist(), "angular_rate_rad_s": gyro.tolist(),
                    "orientation_wxyz": qi.tolist()},
            "feet": pads.tolist(),
            "truth": {"links": links, "q": q.tolist(), "ball": ball, "ball_velocity_m_s": ball_vel.tolist(),
                      "foot_ball_m": max(dist, 0.0)},
        }


def serve(args) -> int:
    model = Model(args.urdf, args.config)
    world = World(model, d_term=args.d_term, d_interval_s=args.d_interval_ms * 1e-3)
    out = sys.stdout
    print(json.dumps({"ok": True, "engine": "mujoco", "version": model.mj.__version__,
                      "links": model.links, "d_term": args.d_term, "d_interval_ms": args.d_interval_ms}),
          file=out, flush=True)
    for line in sys.stdin:
        try:
            req = json.loads(line)
            op = req.get("op")
            if op == "reset":
                links = req.get("links", model.links)
                unknown = [n for n in links if n not in model.body_of]
                if unknown:
                    raise WorldError(f"links not in the URDF: {unknown}")
                world.links_out = links
                ans = world.reset(req)
            elif op == "write":
                ans = world.write(req["q"])
            elif op == "enable":
                ans = world.enable(req["on"])
            elif op == "gains":
                ans = world.gains(req["p"], req["d"])
            elif op == "step_until":
                ans = world.step_until(int(req["t_ns"]))
            elif op == "read":
                ans = world.read()
            elif op == "quit":
                print(json.dumps({"ok": True}), file=out, flush=True)
                return 0
            else:
                raise WorldError(f"unknown op {op!r}")
        except (WorldError, KeyError, TypeError, ValueError) as e:
            ans = {"ok": False, "error": f"{type(e).__name__}: {e}" if not isinstance(e, WorldError) else str(e)}
        print(json.dumps(ans), file=out, flush=True)
    return 0


def check(args) -> int:
    model = Model(args.urdf, args.config)
    if args.save_xml:
        args.save_xml.write_text(model.xml)
    world = World(model, d_term=args.d_term, d_interval_s=args.d_interval_ms * 1e-3)
    world.reset({"seed": 0})
    world.enable(True)
    z0 = float(world.d.qpos[2])
    zmin = z0
    for k in range(1, int(args.seconds * 100) + 1):
        world.step_until(k * 10_000_000)
        zmin = min(zmin, float(world.d.qpos[2]))
    r = world.read()
    pads = np.array(r["feet"])
    out = {"engine": "mujoco", "version": model.mj.__version__, "mass_kg": float(sum(model.model.body_mass)),
           "seconds": args.seconds, "pelvis_z0_m": z0, "pelvis_drop_max_m": z0 - zmin,
           "pad_sum_n": float(pads.sum()), "standing": bool(z0 - zmin < 0.05)}
    print(json.dumps(out))
    return 0 if out["standing"] else 1


def card(args) -> int:
    """The engine's physics card: what the README's engine table compares with rapier."""
    model = Model(args.urdf, args.config)
    out = {"engine": "mujoco", "version": model.mj.__version__}
    # 30 s stance at the configured gains.
    world = World(model, d_term=args.d_term, d_interval_s=args.d_interval_ms * 1e-3)
    world.reset({"seed": 0})
    world.enable(True)
    z0 = float(world.d.qpos[2])
    zmin = z0
    for k in range(1, 3001):
        world.step_until(k * 10_000_000)
        zmin = min(zmin, float(world.d.qpos[2]))
    pads = np.array(world.read()["feet"])
    tilt = 2 * math.degrees(math.asin(min(1.0, float(np.linalg.norm(world.d.qpos[4:6])))))
    out["stance_30s"] = {"pelvis_drop_max_m": z0 - zmin, "pad_sum_n": float(pads.sum()), "tilt_deg": tilt}
    # A servo step: the left knee, 20 degrees from neutral, the robot hung by its pelvis
    # (the root held where it stands, the leg swinging free under gravity), as rapier's
    # sim/tests/physics.rs does it.
    world = World(model, d_term=args.d_term, d_interval_s=args.d_interval_ms * 1e-3)
    world.reset({"seed": 0})
    root = world.d.qpos[0:7].copy()
    world.d.qpos[2] += 0.05  # off the floor
    root[2] += 0.05
    j = [s["name"] for s in model.servo].index("LeftKneePitch")
    goal = np.clip(np.array([s["neutral"] for s in model.servo]), world.lo, world.hi)
    q0 = float(goal[j])
    goal[j] = q0 + math.radians(20.0)
    world.enable(True)
    world.write(goal.tolist())
    angles, peak = [], 0.0
    for k in range(1, 1001):
        world.step_until(k * 1_000_000)
        world.d.qpos[0:7] = root
        world.d.qvel[0:6] = 0.0
        angles.append(float(world._q()[j]))
        peak = max(peak, abs(float(world._w()[j])))
    end = angles[-1]
    t90 = next((k + 1) * 1e-3 for k, a in enumerate(angles) if a - q0 >= 0.9 * (end - q0))
    out["knee_step_20deg_hung"] = {"t90_s": t90, "travel_deg": math.degrees(end - q0), "peak_speed_rad_s": peak,
                                   "no_load_speed_rad_s": float(world.w0[j]),
                                   "final_error_deg": math.degrees(end - goal[j])}
    # The ball rolled at 1 m/s, and dropped from 2 m (centre 2 m + r up).
    world = World(model)
    world.reset({"seed": 0})
    d, a, v = world.d, model.ball_qadr, model.ball_vadr
    d.qpos[a:a + 3] = [3.0, 3.0, BALL_RADIUS_M]
    d.qvel[v:v + 6] = [1.0, 0, 0, 0, 1.0 / BALL_RADIUS_M, 0]
    for k in range(1, 601):
        world.step_until(k * 10_000_000)
    out["ball_roll_1m_s_m"] = float(d.qpos[a]) - 3.0
    world.reset({"seed": 0})
    d.qpos[a:a + 3] = [3.0, -3.0, 2.0 + BALL_RADIUS_M]
    d.qvel[v:v + 6] = 0.0
    peak, falling, landed = 0.0, True, False
    for k in range(1, 3001):
        world.step_until(k * 1_000_000)
        z = float(d.qpos[a + 2]) - BALL_RADIUS_M
        vz = float(d.qvel[v + 2])
        if falling and vz > 0:
            falling, landed = False, True
        if landed:
            peak = max(peak, z)
            if vz < 0:
                break
    out["ball_drop_2m_rebound_m"] = peak
    print(json.dumps(out))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=["serve", "check", "card"])
    ap.add_argument("--urdf", type=pathlib.Path, help="default: the URDF the config names")
    ap.add_argument("--config", type=pathlib.Path, default=DEFAULT_CONFIG)
    ap.add_argument("--d-term", default="error", choices=["error", "position"])
    ap.add_argument("--d-interval-ms", type=float, default=1.0)
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--save-xml", type=pathlib.Path)
    args = ap.parse_args()
    try:
        import mujoco  # noqa: F401
    except ImportError:
        np_missing = " and numpy" if np is None else ""
        print(f"marta_mujoco: {sys.executable} has no mujoco{np_missing}: run `bash scripts/setup-python.sh "
              "--mujoco` (or set MARTA_MUJOCO_VENV)", file=sys.stderr)
        return 2
    try:
        return {"serve": serve, "check": check, "card": card}[args.mode](args)
    except WorldError as e:
        print(f"marta_mujoco: {e}", file=sys.stderr)
        return 2
    except (OSError, tomllib.TOMLDecodeError, KeyError) as e:
        print(f"marta_mujoco: {type(e).__name__}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
