#!/usr/bin/env python3
"""Generate ``marta.urdf`` from the body dimensions below and the joint limits of
``../marta.toml`` (one source of truth for the limits).

    python3 firmware-config/urdf/gen_urdf.py > firmware-config/urdf/marta.urdf

Shapes are boxes, spheres and cylinders only (what URDF 1.0, and so MuJoCo, reads).
Frames: z up, x forward, y left; every link frame is parallel to the world at the
zero pose. Inertias are those of the collision primitive of each link with the
link's mass (solid, uniform density).

ESTIMATES: no public model of Marta exists. Heights and masses follow the thesis
(about 1 m, 8 kg; 23 MX-64 at 126 g, 2 AX-12 at 55 g); every length, mass split and
inertia below is an estimate from those facts, not a measurement.
"""
import math
import pathlib
import tomllib

HERE = pathlib.Path(__file__).resolve().parent
CONFIG = tomllib.loads((HERE.parent / "marta.toml").read_text())
LIMITS = {j["name"]: (math.radians(j["min_deg"]), math.radians(j["max_deg"])) for j in CONFIG["joints"]}
SERVO = {j["name"]: j["servo"] for j in CONFIG["joints"]}
SUPPLY_V = {b["name"]: b["supply_voltage_v"] for b in CONFIG["buses"]}
BUS = {j["name"]: j["bus"] for j in CONFIG["joints"]}
RPM = 2 * math.pi / 60


def motor_at(servo, volts):
    """Stall torque (N m) and no-load speed (rad/s) at the bus's supply voltage: the
    datasheet lines of firmware-config/src/servo.rs (ServoModel::motor_at), which the
    simulator uses; a test (firmware-config/tests/urdf_limits.rs) checks they agree."""
    if servo == "MX-64":  # (12 V, 6.0 N m, 63 rpm) .. (14.8 V, 7.3 N m, 78 rpm)
        t = (volts - 12.0) / (14.8 - 12.0)
        return 6.0 + t * (7.3 - 6.0), (63.0 + t * (78.0 - 63.0)) * RPM
    if servo == "AX-12":  # (12 V, 1.5 N m, 59 rpm), proportional to the voltage
        k = volts / 12.0
        return 1.5 * k, 59.0 * RPM * k
    raise SystemExit(f"gen_urdf.py: unknown servo model {servo!r}")

# ---- dimensions (m) and masses (kg): estimates ------------------------------
SOLE_TO_ANKLE = 0.045      # ankle pitch/roll axes above the sole
SHIN = 0.21                # knee to ankle
THIGH = 0.21               # hip pitch/roll to knee
HIP_YAW_DROP = 0.040       # leg yaw axis to hip roll/pitch axes
PELVIS_TO_LEG = 0.040      # pelvis origin to leg yaw axis (down)
HIP_SPACING = 0.050        # leg yaw axis lateral offset (each side)
PELVIS_TO_WAIST = 0.060    # pelvis origin to the waist joints (up)
TORSO_H = 0.250            # waist joints to neck yaw axis
SHOULDER_Y = 0.115
SHOULDER_Z = 0.215         # above the waist joints
UPPER_ARM = 0.140
FOREARM = 0.150
HEAD_R = 0.060
SERVO_BOX = (0.040, 0.035, 0.050)   # an MX-64 with its bracket
MX64 = 0.126
AX12 = 0.055

BODY = {
    # name: (mass, shape)
    "pelvis": (1.00, ("box", (0.10, 0.16, 0.08), (0.0, 0.0, 0.0))),
    "waist_yaw_link": (MX64, ("box", SERVO_BOX, (0.0, 0.0, 0.0))),
    "waist_pitch_link": (MX64, ("box", SERVO_BOX, (0.0, 0.0, 0.0))),
    "torso": (None, ("box", (0.12, 0.20, 0.22), (0.0, 0.0, 0.13))),  # rest of the 8 kg
    "neck_link": (AX12 + 0.02, ("box", (0.032, 0.05, 0.04), (0.0, 0.0, 0.02))),
    "head": (0.30, ("sphere", HEAD_R, (0.0, 0.0, HEAD_R + 0.01))),
}
ARM = {
    "shoulder_link": (MX64, ("box", SERVO_BOX, (0.0, 0.0, 0.0))),
    "upper_arm": (0.25, ("cylinder", (0.025, UPPER_ARM - 0.01), (0.0, 0.0, -UPPER_ARM / 2))),
    "forearm": (0.20, ("cylinder", (0.022, FOREARM - 0.01), (0.0, 0.0, -FOREARM / 2))),
}
LEG = {
    "hip_yaw_link": (MX64, ("box", SERVO_BOX, (0.0, 0.0, -HIP_YAW_DROP / 2))),
    "hip_roll_link": (MX64, ("box", SERVO_BOX, (0.0, 0.0, 0.0))),
    "thigh": (0.55, ("box", (0.06, 0.07, THIGH - 0.03), (0.0, 0.0, -THIGH / 2))),
    "shin": (0.45, ("box", (0.055, 0.065, SHIN - 0.03), (0.0, 0.0, -SHIN / 2))),
    "ankle_link": (MX64, ("box", SERVO_BOX, (0.0, 0.0, 0.0))),
    # The sole box: its bottom face is the sole plane. The simulator replaces its
    # lowest 4 mm by the seven pressure pads of marta.toml.
    "foot": (0.25, ("box", (0.150, 0.090, 0.020), (0.0075, 0.0, 0.010 - SOLE_TO_ANKLE))),
    "toe": (0.06, ("box", (0.045, 0.090, 0.015), (0.0225, 0.0, 0.0075 - 0.015))),
}
TOE_JOINT = (0.0825, 0.0, -(SOLE_TO_ANKLE - 0.015))   # from the ankle: front edge of the foot box


def inertia(mass, shape):
    kind, dims, _ = shape
    if kind == "box":
        x, y, z = dims
        return (mass / 12 * (y * y + z * z), mass / 12 * (x * x + z * z), mass / 12 * (x * x + y * y))
    if kind == "sphere":
        i = 0.4 * mass * dims * dims
        return (i, i, i)
    if kind == "cylinder":  # solid cylinder of radius r, length l, along z
        r, l = dims
        ixx = mass * (3 * r * r + l * l) / 12
        return (ixx, ixx, 0.5 * mass * r * r)
    raise ValueError(kind)


def geometry(shape):
    kind, dims, _ = shape
    if kind == "box":
        return '<box size="%.4f %.4f %.4f"/>' % dims
    if kind == "sphere":
        return '<sphere radius="%.4f"/>' % dims
    r, l = dims
    return '<cylinder radius="%.4f" length="%.4f"/>' % (r, l)


def v3(v):
    return "%.4f %.4f %.4f" % tuple(v)


out = []


def link(name, mass, shape, collision_name=None):
    ixx, iyy, izz = inertia(mass, shape)
    origin = v3(shape[2])
    cname = f' name="{collision_name}"' if collision_name else ""
    out.append(f"""  <link name="{name}">
    <inertial>
      <origin xyz="{origin}" rpy="0 0 0"/>
      <mass value="{mass:.4f}"/>
      <inertia ixx="{ixx:.6e}" ixy="0" ixz="0" iyy="{iyy:.6e}" iyz="0" izz="{izz:.6e}"/>
    </inertial>
    <visual>
      <origin xyz="{origin}" rpy="0 0 0"/>
      <geometry>{geometry(shape)}</geometry>
    </visual>
    <collision{cname}>
      <origin xyz="{origin}" rpy="0 0 0"/>
      <geometry>{geometry(shape)}</geometry>
    </collision>
  </link>""")


def joint(name, parent, child, xyz, axis):
    lo, hi = LIMITS[name]
    effort, speed = motor_at(SERVO[name], SUPPLY_V[BUS[name]])
    out.append(f"""  <joint name="{name}" type="revolute">
    <parent link="{parent}"/>
    <child link="{child}"/>
    <origin xyz="{v3(xyz)}" rpy="0 0 0"/>
    <axis xyz="{v3(axis)}"/>
    <limit lower="{lo:.6f}" upper="{hi:.6f}" effort="{effort:.3f}" velocity="{speed:.3f}"/>
  </joint>""")


masses = [m for m, _ in BODY.values() if m is not None]
masses += [2 * m for m, _ in ARM.values()] + [2 * m for m, _ in LEG.values()]
TOTAL = 8.0
torso_mass = TOTAL - sum(masses)
BODY["torso"] = (torso_mass, BODY["torso"][1])

for name, (m, s) in BODY.items():
    link(name, m, s)
for side in ("left", "right"):
    for name, (m, s) in ARM.items():
        link(f"{side}_{name}", m, s)
    for name, (m, s) in LEG.items():
        link(f"{side}_{name}", m, s, "sole" if name in ("foot", "toe") else None)

# Waist: a spherical joint as three revolutes (yaw, pitch, roll) at one point.
joint("HipYaw", "pelvis", "waist_yaw_link", (0, 0, PELVIS_TO_WAIST), (0, 0, 1))
joint("HipPitch", "waist_yaw_link", "waist_pitch_link", (0, 0, 0), (0, 1, 0))
joint("HipRoll", "waist_pitch_link", "torso", (0, 0, 0), (1, 0, 0))
joint("NeckYaw", "torso", "neck_link", (0, 0, TORSO_H), (0, 0, 1))
joint("HeadPitch", "neck_link", "head", (0, 0, 0.04), (0, 1, 0))
for side, s in (("left", 1), ("right", -1)):
    cap = side.capitalize()
    joint(f"{cap}ShoulderPitch", "torso", f"{side}_shoulder_link", (0, s * SHOULDER_Y, SHOULDER_Z), (0, -1, 0))
    joint(f"{cap}ShoulderRoll", f"{side}_shoulder_link", f"{side}_upper_arm", (0, 0, 0), (s, 0, 0))
    joint(f"{cap}ElbowPitch", f"{side}_upper_arm", f"{side}_forearm", (0, 0, -UPPER_ARM), (0, -1, 0))
    # Leg: yaw, roll, pitch (hip); knee; ankle pitch, roll; toe ("fingers") pitch.
    joint(f"{cap}LegYaw", "pelvis", f"{side}_hip_yaw_link", (0, s * HIP_SPACING, -PELVIS_TO_LEG), (0, 0, s))
    joint(f"{cap}PelvisRoll", f"{side}_hip_yaw_link", f"{side}_hip_roll_link", (0, 0, -HIP_YAW_DROP), (s, 0, 0))
    joint(f"{cap}PelvisPitch", f"{side}_hip_roll_link", f"{side}_thigh", (0, 0, 0), (0, -1, 0))
    joint(f"{cap}KneePitch", f"{side}_thigh", f"{side}_shin", (0, 0, -THIGH), (0, -1, 0))
    joint(f"{cap}AnklePitch", f"{side}_shin", f"{side}_ankle_link", (0, 0, -SHIN), (0, 1, 0))
    joint(f"{cap}AnkleRoll", f"{side}_ankle_link", f"{side}_foot", (0, 0, 0), (s, 0, 0))
    joint(f"{cap}FingersPitch", f"{side}_foot", f"{side}_toe", TOE_JOINT, (0, -1, 0))

height = SOLE_TO_ANKLE + SHIN + THIGH + HIP_YAW_DROP + PELVIS_TO_LEG + PELVIS_TO_WAIST + TORSO_H + 0.04 + 2 * HEAD_R + 0.01
print(f"""<?xml version="1.0"?>
<!-- Marta humanoid (Lessa 2022, thesis 4.5.1). GENERATED by gen_urdf.py from its
     dimension table and the joint limits of marta.toml: edit those, then run
       python3 firmware-config/urdf/gen_urdf.py > firmware-config/urdf/marta.urdf
     ESTIMATES: every length, mass and inertia (no public model of Marta exists).
     Total mass {TOTAL:.2f} kg, standing height {height:.3f} m, sole at z = -{PELVIS_TO_LEG + HIP_YAW_DROP + THIGH + SHIN + SOLE_TO_ANKLE:.3f} m
     below the pelvis origin. z up, x forward, y left. Effort = stall torque (N m) and
     velocity = no-load speed (rad/s), each at its bus's supply voltage in marta.toml. -->
<robot name="marta">""")
print("\n".join(out))
print("</robot>")
