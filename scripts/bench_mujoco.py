#!/usr/bin/env python3
"""MuJoCo speed reference for the rapier simulator (sim/): the same robot, world and
standing task, stepped by MuJoCo.

    bash scripts/setup-python.sh --mujoco     # .venv-mujoco, requirements-mujoco.txt
    .venv-mujoco/bin/python scripts/bench_mujoco.py [--seconds 10] [--processes 1 2]

What it builds (the world of sim/src/robot.rs):
  * marta.urdf loaded by MuJoCo's URDF importer (one body per link, collision geoms
    only), a free joint on the root link (pelvis);
  * a ground plane at z = 0, friction 0.9; gravity 9.81; timestep 1 ms;
  * the robot standing in the neutral pose of marta.toml, lifted so that its lowest
    collision geom (the soles) touches z = 0;
  * a 0.45 kg ball of radius 0.11 m on the ground, 0.30 m ahead (+x) of the right
    ankle;
  * contacts as in the rapier world: every robot geom with the floor and the ball,
    left leg with right leg, nothing else (MuJoCo also drops parent/child pairs);
  * one actuator per joint, in marta.toml's joint order, standing in for the
    Dynamixel servo of sim/src/servo.rs (see servo_params below).

It holds the neutral pose for --seconds simulated seconds, checks the robot stays
standing (largest pelvis drop < 5 cm) and times mj_step: first in one process, then
in N independent processes at once (--processes). mj_step is single-threaded (no
MuJoCo thread pool is bound). One JSON object goes to stdout, progress to stderr;
the exit status is 1 when the robot did not stay standing.

Servo model (sim/src/servo.rs) and how it is approximated here. The servo computes a
duty d from the position error e (ticks) and the DC motor gives

    tau = k (d w0 - w),  k = tau_stall / w0,  |tau| <= tau_stall
    MX-64:  d = clamp(Kp e / 1023, -1, 1),  Kp = P / 8        (4096 ticks / turn)
    AX-12:  d = clamp((|e| - margin) / slope, 0, 1) sign(e)    (1024 ticks / 300 deg)

Unsaturated, that is a PD servo tau = kp (goal - q) - k w with
kp = tau_stall * ticks_per_rad * Kp / 1023 (MX-64) or tau_stall * ticks_per_rad /
slope (AX-12), clamped to +-tau_stall. MuJoCo gets:
  * a `general` position actuator  force = kp (ctrl - q), forcerange +-tau_stall,
    ctrl = the goal (neutral pose), ctrlrange = the joint limits;
  * the back-EMF term -k w as the joint's `damping` (default: Euler integrator,
    which integrates joint damping implicitly). With the damping in the actuator's
    bias instead (force = kp (ctrl - q) - k w), Euler treats it explicitly and the
    light joints (toe: I ~ 5e-5 kg m^2, k dt / I ~ 20) chatter at the force limit
    (several degrees of error at 1 ms); --integrator implicitfast puts it in the
    actuator bias, where that integrator treats it implicitly.
  Approximated / left out:
  * duty saturation: MuJoCo clamps the total force at tau_stall instead of clamping
    the duty at +-1 (the same at rest; differs only beyond 11.2 deg of error for P=64,
    22.5 deg for P=32, while the joint moves). With the damping on the joint (Euler)
    the -k w term also sits outside the +-tau_stall clamp;
  * encoder and goal quantisation to ticks, and the AX-12 compliance margin (a
    1-tick dead band) are ignored: continuous angles;
  * I and D gains (all zero in marta.toml) are not modelled;
  * torque-off behaviour, torque limit and torque scale (all servos on, 100 %);
  * rotor inertia as joint `armature` (0.005 kg m^2 MX-64, 0.001 AX-12), the values the
    rapier model adds to both links of each joint (rapier has no joint-space armature).
Other differences from the rapier world: contacts are MuJoCo's soft contacts (default
solref/solimp, pyramidal friction cones, condim 3); friction pairs combine by max in
MuJoCo and by average in rapier, so the ball's friction is given with priority as
the rapier average (0.6 with 0.9 -> 0.75); no ball restitution (0.6 in rapier) and
no ball linear/angular damping (0.3 in rapier), both immaterial for a ball at rest.
The rapier sim also splits the lowest 4 mm of each sole into 7 pressure pads per foot;
--pads reproduces that (pad friction 0.95, the rapier average of 1.0 and 0.9).
"""
import argparse
import json
import math
import multiprocessing as mp
import os
import pathlib
import sys
import time
import tomllib
import xml.etree.ElementTree as ET

import mujoco
import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
# The MJCF import and its edits (collision names, contact groups, pads), the datasheet
# motor and the geometry helpers are the evaluation world's (tools/mujoco/marta_mujoco.py).
sys.path.insert(0, str(HERE.parent / "tools" / "mujoco"))
from marta_mujoco import CONTACT_BITS, Mjcf, fmt, lowest_point, motor_at  # noqa: E402
REPO = HERE.parent
DEFAULT_URDF = REPO / "firmware-config" / "urdf" / "marta.urdf"
DEFAULT_CONFIG = REPO / "firmware-config" / "marta.toml"

# The world of sim/src/robot.rs (SimConfig::default) and sim/src/model.rs.
TIMESTEP_S = 0.001
GRAVITY = 9.81
GROUND_FRICTION = 0.9
ROBOT_FRICTION = 0.9
BALL_MASS_KG = 0.45
BALL_RADIUS_M = 0.11
BALL_AHEAD_M = 0.30
BALL_FRICTION = 0.75  # rapier: average of the ball's 0.6 and the others' 0.9
BALL_ANKLE_JOINT = "RightAnkleRoll"  # the ball is placed ahead of this joint's child
ARMATURE = {"MX-64": 0.005, "AX-12": 0.001}  # kg m^2, = sim/src/model.rs
PAD_FRICTION = 0.95  # rapier: average of the pad's 1.0 and the ground's 0.9
FULL_DUTY_COUNTS = 1023.0
STANDING_DROP_M = 0.05
SAMPLE_STEPS = 10  # pelvis height and contact count sampled every 10 ms

SERVO_TICKS = {"MX-64": (4096, 2 * math.pi), "AX-12": (1024, math.radians(300.0))}
RPM = 2 * math.pi / 60


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def servo_params(joint, volts):
    """PD equivalent of the unsaturated servo of sim/src/servo.rs (see module doc)."""
    tau, w0 = motor_at(joint["servo"], volts)
    ticks, span = SERVO_TICKS[joint["servo"]]
    ticks_per_rad = ticks / span
    g = joint["gains"]
    if "p" in g:  # MX-64 PID registers; duty = Kp e / 1023, Kp = P / 8
        kp = tau * ticks_per_rad * (g["p"] / 8.0) / FULL_DUTY_COUNTS
    else:  # AX-12 compliance: duty = (|e| - margin) / slope
        kp = tau * ticks_per_rad / max(g["compliance_slope"], 1)
    return {"kp": kp, "kv": tau / w0, "tau_stall": tau, "w0": w0, "volts": volts}


def build_model(urdf_path, config_path, pads=False, integrator="Euler"):
    """The full MJCF (robot, free root, floor, ball, servos) and a description."""
    cfg = tomllib.loads(pathlib.Path(config_path).read_text())
    volts = {b["name"]: b["supply_voltage_v"] for b in cfg["buses"]}
    joints = cfg["joints"]
    mjcf = Mjcf(mujoco, urdf_path, retry_balanced=True)
    mjcf.check_joints(joints)
    bare, root, world, pelvis, jel = mjcf.bare, mjcf.root, mjcf.world, mjcf.pelvis, mjcf.joints
    mjcf.set_contacts(ROBOT_FRICTION)
    # Pressure pads (optional): the lowest 4 mm of each sole box becomes 7 pads/foot.
    npads = sum(map(len, mjcf.add_pads(cfg["foot_boards"], PAD_FRICTION))) if pads else 0

    # Servos: joint damping (Euler) or actuator bias (implicitfast) for -k w.
    damping_in_actuator = integrator.lower() != "euler"
    servo = {}
    act = ET.SubElement(root, "actuator")
    for j in joints:
        bus = j["bus"]
        p = servo_params(j, volts[bus])
        lo, hi = math.radians(j["min_deg"]), math.radians(j["max_deg"])
        goal = min(max(math.radians(j["neutral_deg"]), lo), hi)
        e = jel[j["name"]]
        e.attrib.pop("actuatorfrcrange", None)  # URDF effort (14.8 V figure): ours below
        kv_act = p["kv"] if damping_in_actuator else 0.0
        # Reflected rotor inertia, as in the rapier model (sim/src/model.rs
        # ARMATURE_MX64 / ARMATURE_AX12); MuJoCo's armature is joint-space.
        e.set("armature", repr(ARMATURE[j["servo"]]))
        if not damping_in_actuator:
            e.set("damping", repr(p["kv"]))
        ET.SubElement(
            act, "general", name=j["name"], joint=j["name"],
            gaintype="fixed", gainprm=repr(p["kp"]),
            biastype="affine", biasprm=f"0 {-p['kp']!r} {-kv_act!r}",
            ctrlrange=f"{lo!r} {hi!r}", ctrllimited="true",
            forcerange=f"{-p['tau_stall']!r} {p['tau_stall']!r}", forcelimited="true",
        )
        servo[j["name"]] = dict(p, goal=goal, servo=j["servo"])

    # Standing placement: FK of the bare robot (pelvis at the origin) in the pose.
    goal = {n: s["goal"] for n, s in servo.items()}
    bare_data = mujoco.MjData(bare)
    for jid in range(bare.njnt):
        bare_data.qpos[bare.jnt_qposadr[jid]] = goal[mujoco.mj_id2name(bare, mujoco.mjtObj.mjOBJ_JOINT, jid)]
    mujoco.mj_forward(bare, bare_data)
    # (the pads, when added, share the sole plane: the bare soles' bottoms)
    lift = -lowest_point(mujoco, bare, bare_data, range(bare.ngeom))
    ankle_body = bare.jnt_bodyid[mujoco.mj_name2id(bare, mujoco.mjtObj.mjOBJ_JOINT, BALL_ANKLE_JOINT)]
    ankle = bare_data.xpos[ankle_body].copy()
    pelvis_pos = np.array([float(x) for x in (pelvis.get("pos") or "0 0 0").split()])
    if np.any(pelvis_pos != 0) or pelvis.get("quat") not in (None, "1 0 0 0"):
        raise ValueError("root body of the imported URDF is not at the origin")
    pelvis.set("pos", fmt([0.0, 0.0, lift]))
    pelvis.insert(0, ET.Element("freejoint", name="root"))

    # World: options, floor, ball, standing keyframe.
    root.insert(1, ET.Element(
        "option", timestep=repr(TIMESTEP_S), gravity=f"0 0 {-GRAVITY!r}", integrator=integrator,
    ))
    ct, ca = CONTACT_BITS["env"]
    world.insert(0, ET.Element(
        "geom", name="floor", type="plane", size="50 50 0.1", pos="0 0 0",
        friction=f"{GROUND_FRICTION} 0.005 0.0001", contype=str(ct), conaffinity=str(ca),
    ))
    ball = ET.SubElement(world, "body", name="ball",
                         pos=fmt([ankle[0] + BALL_AHEAD_M, ankle[1], BALL_RADIUS_M]))
    ET.SubElement(ball, "freejoint", name="ball")
    ET.SubElement(
        ball, "geom", name="ball", type="sphere", size=repr(BALL_RADIUS_M), mass=repr(BALL_MASS_KG),
        friction=f"{BALL_FRICTION} 0.005 0.0001", priority="1", contype=str(ct), conaffinity=str(ca),
    )
    ET.SubElement(ET.SubElement(root, "keyframe"), "key", name="stand",
                  ctrl=fmt([servo[j["name"]]["goal"] for j in joints]))
    xml = ET.tostring(root, encoding="unicode")
    info = {"lift_m": lift, "pads": npads, "servo": servo, "damping_in_actuator": damping_in_actuator}
    return xml, info


def prepare(xml):
    """Compiled model and data in the standing keyframe (untimed)."""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_KEY, "stand"))
    mujoco.mj_forward(model, data)
    return model, data


def hold(model, data, seconds):
    """Hold the neutral pose for `seconds` (timed); returns timing and the standing check."""
    pelvis = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "root")]
    z0 = float(data.qpos[pelvis + 2])
    zmin = z0
    steps = int(round(seconds / model.opt.timestep))
    ncon = 0
    samples = 0
    done = 0
    t0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    while done < steps:
        n = min(SAMPLE_STEPS, steps - done)
        mujoco.mj_step(model, data, nstep=n)
        done += n
        zmin = min(zmin, float(data.qpos[pelvis + 2]))
        ncon += data.ncon
        samples += 1
    t1 = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    z1 = float(data.qpos[pelvis + 2])
    warnings = {
        mujoco.mjtWarning(i).name: int(data.warning[i].number)
        for i in range(len(data.warning)) if data.warning[i].number
    }
    return dict(
        steps=steps, t_start_ns=t0, t_end_ns=t1, elapsed_s=(t1 - t0) * 1e-9,
        pelvis_z0_m=z0, pelvis_z_end_m=z1, pelvis_drop_end_m=z0 - z1, pelvis_drop_max_m=z0 - zmin,
        mean_contacts=ncon / max(samples, 1), finite=bool(np.all(np.isfinite(data.qpos))),
        warnings=warnings,
    )


def _worker(xml, seconds, barrier, queue, index):
    try:
        model, data = prepare(xml)
        barrier.wait()  # all processes start stepping together
        queue.put((index, hold(model, data, seconds)))
    except BaseException as e:  # report instead of hanging the parent
        try:
            barrier.abort()
        finally:
            queue.put((index, {"error": repr(e)}))


def run_parallel(xml, seconds, nproc):
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(nproc)
    queue = ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(xml, seconds, barrier, queue, i)) for i in range(nproc)]
    for p in procs:
        p.start()
    results = [None] * nproc
    for _ in range(nproc):
        i, r = queue.get()
        results[i] = r
    for p in procs:
        p.join()
    errors = [r["error"] for r in results if "error" in r]
    if errors:
        raise RuntimeError(f"worker failed: {errors[0]}")
    return results


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--urdf", type=pathlib.Path, default=DEFAULT_URDF)
    ap.add_argument("--config", type=pathlib.Path, default=DEFAULT_CONFIG)
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--processes", type=int, nargs="+", default=[1, 2],
                    help="process counts to run in parallel (default: 1 2)")
    ap.add_argument("--pads", action="store_true",
                    help="split the soles into the 7 pressure pads per foot of the rapier sim")
    ap.add_argument("--integrator", default="Euler", choices=["Euler", "implicitfast"],
                    help="Euler (MuJoCo's default; servo damping on the joint) or implicitfast "
                         "(servo damping in the actuator bias)")
    ap.add_argument("--save-xml", type=pathlib.Path, help="write the generated MJCF here")
    args = ap.parse_args()
    if args.seconds <= 0 or any(n < 1 for n in args.processes):
        ap.error("--seconds must be > 0 and --processes >= 1")

    xml, info = build_model(args.urdf, args.config, pads=args.pads, integrator=args.integrator)
    if args.save_xml:
        args.save_xml.write_text(xml)
        log(f"MJCF written to {args.save_xml}")
    model = mujoco.MjModel.from_xml_string(xml)
    log(f"mujoco {mujoco.__version__}: nbody {model.nbody} njnt {model.njnt} nv {model.nv} "
        f"ngeom {model.ngeom} nu {model.nu} mass {sum(model.body_mass):.3f} kg, "
        f"robot lifted {info['lift_m']:.4f} m, integrator {args.integrator}, pads {info['pads']}")
    for name, s in info["servo"].items():
        log(f"  {name:18s} {s['servo']} @ {s['volts']:4.1f} V  kp {s['kp']:7.3f} N m/rad  "
            f"kv {s['kv']:.4f} N m s/rad  tau_stall {s['tau_stall']:.2f} N m")

    runs = []
    standing = True
    drop = 0.0
    for n in args.processes:
        log(f"running {n} process(es) x {args.seconds} s simulated ...")
        res = run_parallel(xml, args.seconds, n)
        rates = [r["steps"] / r["elapsed_s"] for r in res]
        window = (max(r["t_end_ns"] for r in res) - min(r["t_start_ns"] for r in res)) * 1e-9
        total = sum(r["steps"] for r in res) / window
        per = sum(rates) / n
        for r in res:
            ok = r["finite"] and r["pelvis_drop_max_m"] < STANDING_DROP_M
            standing &= ok
            drop = max(drop, r["pelvis_drop_max_m"])
            log(f"  {r['steps']} steps in {r['elapsed_s']:.3f} s: {r['steps'] / r['elapsed_s']:.0f} steps/s, "
                f"pelvis z {r['pelvis_z0_m']:.4f} -> {r['pelvis_z_end_m']:.4f} m "
                f"(max drop {r['pelvis_drop_max_m'] * 100:.2f} cm), {r['mean_contacts']:.1f} contacts, "
                f"warnings {r['warnings'] or 'none'}{'' if ok else '  NOT STANDING'}")
        runs.append({
            "processes": n,
            "physics_steps_per_s_total": round(total, 1),
            "physics_steps_per_s_per_process": round(per, 1),
            "physics_steps_per_s_each": [round(x, 1) for x in rates],
            "realtime_factor": round(per * model.opt.timestep, 3),
            "realtime_factor_total": round(total * model.opt.timestep, 3),
            "wall_s": round(window, 4),
            "mean_contacts": round(sum(r["mean_contacts"] for r in res) / n, 2),
        })

    out = {
        "engine": "mujoco",
        "version": mujoco.__version__,
        "integrator": args.integrator,
        "solver": mujoco.mjtSolver(model.opt.solver).name,
        "cone": mujoco.mjtCone(model.opt.cone).name,
        "timestep_s": model.opt.timestep,
        "nbody": model.nbody,
        "njnt": model.njnt,
        "nv": model.nv,
        "ngeom": model.ngeom,
        "nu": model.nu,
        "pads": info["pads"],
        "seconds": args.seconds,
        "standing": standing,
        "pelvis_drop_m": round(drop, 5),
        "cpu_count": os.cpu_count(),
        "runs": runs,
    }
    print(json.dumps(out))
    return 0 if standing else 1


if __name__ == "__main__":
    sys.exit(main())
