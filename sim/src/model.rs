//! Marta's kinematic tree, built from the URDF and `marta.toml` once, shared by every
//! world: links (mass, inertia, collision primitives), revolute joints (origin, axis,
//! position in the joint order), pressure pads and the IMU mount, and forward
//! kinematics in nalgebra.

use marta_config::config::{RobotConfig, Side};
use marta_config::{FOOT_SENSOR_COUNT, JOINT_COUNT};
use nalgebra::{Isometry3, Matrix3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use crate::SimError;
use marta_config::urdf::urdf_rs;

/// Thickness of a pressure pad, m (FlexiForce A201 with its puck, estimate).
pub const PAD_THICKNESS_M: f64 = 0.004;
/// Half side of a square pressure pad, m (the A201's 9.53 mm sensing disc, rounded up).
pub const PAD_HALF_SIDE_M: f64 = 0.006;

/// Reflected rotor inertia of a servo about its output axis, kg m^2 (estimate: rotor
/// inertia times the gear ratio squared; MX-64 200:1, AX-12 254:1).
///
/// rapier has no joint-space armature (MuJoCo's `armature`), so it is added to the
/// inertia of both links of the joint, about the joint axis. For the joint's own motion
/// that is the rotor's reflected inertia; in whole-body rotation it overstates the links'
/// inertia slightly (14 servo links x 5e-3 kg m^2 against about 2 kg m^2 for the robot
/// about an ankle). It also conditions the impulse-joint solver: without it the 126 g
/// servo links between co-located joints (hip, ankle, shoulder) take a motor's impulse
/// themselves and pass too little down the chain. Measured on a step of
/// RightShoulderRoll (servo model: 6.0 N m in the first step): 1.6 N m with the armature
/// on the child link only (4 substeps), 5.6 N m with it on both links (1 substep, 8
/// iterations).
pub fn armature_kg_m2(model: marta_config::servo::ServoModel) -> f64 {
    match model {
        marta_config::servo::ServoModel::Mx64 => ARMATURE_MX64,
        marta_config::servo::ServoModel::Ax12 => ARMATURE_AX12,
    }
}

/// See [`armature_kg_m2`].
pub const ARMATURE_MX64: f64 = 0.005;
/// See [`armature_kg_m2`].
pub const ARMATURE_AX12: f64 = 0.001;

/// Collision group a link belongs to (robot self-collision is limited to leg-vs-leg;
/// arms and torso never touch in the kick and testing them costs time).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyGroup {
    /// Links below `LeftLegYaw`.
    LeftLeg,
    /// Links below `RightLegYaw`.
    RightLeg,
    /// Pelvis, torso, arms, head.
    Upper,
}

/// A collision primitive in its link's frame.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// Box with half extents, m.
    Cuboid(Vector3<f64>),
    /// Sphere radius, m.
    Ball(f64),
    /// Cylinder along the local z axis (URDF convention): radius and half length, m.
    Cylinder {
        /// Radius, m.
        radius: f64,
        /// Half the length, m.
        half_length: f64,
    },
}

/// One collider of a link.
#[derive(Debug, Clone, PartialEq)]
pub struct ColliderSpec {
    /// Pose of the shape in the link frame.
    pub origin: Isometry3<f64>,
    /// The shape.
    pub shape: Shape,
}

/// One rigid link.
#[derive(Debug, Clone, PartialEq)]
pub struct LinkSpec {
    /// URDF link name.
    pub name: String,
    /// Index of the joint that moves this link (None for the root).
    pub parent_joint: Option<usize>,
    /// Mass, kg.
    pub mass: f64,
    /// Centre of mass in the link frame, m.
    pub com: Point3<f64>,
    /// Inertia tensor about the CoM in the link frame, kg m^2: the URDF's, plus the
    /// armature of every servo whose joint this link is a side of ([`armature_kg_m2`]).
    pub inertia: Matrix3<f64>,
    /// The armature part of `inertia`, per servo: `(joint order, a a^T * armature)` for
    /// each joint this link is a side of (`a` its axis in the link frame), kg m^2. The
    /// domain randomisation scales each servo's share ([`crate::randomize`]).
    pub armature: Vec<(usize, Matrix3<f64>)>,
    /// Collision shapes (the sole box already shortened above the pads).
    pub colliders: Vec<ColliderSpec>,
    /// Collision group.
    pub group: BodyGroup,
}

/// One revolute joint.
#[derive(Debug, Clone, PartialEq)]
pub struct JointSpec {
    /// Table-2 name.
    pub name: String,
    /// Parent link index.
    pub parent: usize,
    /// Child link index.
    pub child: usize,
    /// Child frame at zero angle, in the parent frame.
    pub origin: Isometry3<f64>,
    /// Rotation axis in the child (= joint) frame.
    pub axis: Unit<Vector3<f64>>,
    /// Position of this joint in the joint order of `marta.toml`.
    pub order: usize,
}

/// One pressure pad.
#[derive(Debug, Clone, PartialEq)]
pub struct PadSpec {
    /// Link carrying the pad.
    pub link: usize,
    /// Centre of the pad's bottom face in the link frame (on the sole plane), m.
    pub centre: Point3<f64>,
}

/// Marta as the simulator needs her.
#[derive(Debug, Clone)]
pub struct RobotModel {
    /// Links; the root (pelvis) first, parents before children.
    pub links: Vec<LinkSpec>,
    /// Joints, in tree order (parents before children).
    pub joints: Vec<JointSpec>,
    /// For each position in the joint order, the index into `joints`.
    pub by_order: [usize; JOINT_COUNT],
    /// Pads, `[left, right][sensor]`, in `marta.toml` order.
    pub pads: [[PadSpec; FOOT_SENSOR_COUNT]; 2],
    /// IMU link and the sensor's pose in it.
    pub imu: (usize, Isometry3<f64>),
    /// Links whose height marks a fall.
    pub fall_links: Vec<usize>,
    /// Total mass, kg.
    pub mass: f64,
    /// For each joint (index into `joints`), which links are on its child side.
    child_side: Vec<Vec<bool>>,
}

fn origin(o: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = o.xyz.0;
    let [r, p, yaw] = o.rpy.0;
    Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::from_euler_angles(r, p, yaw))
}

impl RobotModel {
    /// Build the model; every unsupported URDF feature is an error naming the link or joint.
    pub fn new(cfg: &RobotConfig) -> Result<Self, SimError> {
        let urdf = &cfg.urdf.robot;
        let root = cfg
            .urdf
            .root_link()
            .ok_or_else(|| SimError::Model("URDF has no single root link".into()))?;
        // Breadth-first from the root so parents precede children.
        let mut link_names = vec![root.to_string()];
        let mut joints: Vec<JointSpec> = Vec::new();
        let mut k = 0;
        while k < link_names.len() {
            let parent = k;
            let parent_name = link_names[parent].clone();
            for j in urdf.joints.iter().filter(|j| j.parent.link == parent_name) {
                if !matches!(j.joint_type, urdf_rs::JointType::Revolute) {
                    return Err(SimError::Model(format!(
                        "URDF joint \"{}\" is {:?}; the simulator supports revolute joints only",
                        j.name, j.joint_type
                    )));
                }
                let order = cfg
                    .joint_index(&j.name)
                    .ok_or_else(|| SimError::Model(format!("URDF joint \"{}\" is not in marta.toml", j.name)))?;
                let [ax, ay, az] = j.axis.xyz.0;
                let axis = Unit::try_new(Vector3::new(ax, ay, az), 1e-9)
                    .ok_or_else(|| SimError::Model(format!("URDF joint \"{}\" has a zero axis", j.name)))?;
                link_names.push(j.child.link.clone());
                joints.push(JointSpec {
                    name: j.name.clone(),
                    parent,
                    child: link_names.len() - 1,
                    origin: origin(&j.origin),
                    axis,
                    order,
                });
            }
            k += 1;
        }
        let link_index = |name: &str| link_names.iter().position(|n| n == name);

        // Collision groups by subtree.
        let subtree_of = |joint_name: &str| -> Vec<usize> {
            let mut out = Vec::new();
            if let Some(j) = joints.iter().find(|j| j.name == joint_name) {
                out.push(j.child);
                let mut i = 0;
                while i < out.len() {
                    let l = out[i];
                    out.extend(joints.iter().filter(|j| j.parent == l).map(|j| j.child));
                    i += 1;
                }
            }
            out
        };
        let left = subtree_of("LeftLegYaw");
        let right = subtree_of("RightLegYaw");

        let mut links = Vec::with_capacity(link_names.len());
        for (i, name) in link_names.iter().enumerate() {
            let u = cfg.urdf.link(name).expect("link names come from the URDF");
            let inertial = &u.inertial;
            let io = origin(&inertial.origin);
            let ui = &inertial.inertia;
            let local = Matrix3::new(ui.ixx, ui.ixy, ui.ixz, ui.ixy, ui.iyy, ui.iyz, ui.ixz, ui.iyz, ui.izz);
            let r = io.rotation.to_rotation_matrix();
            let mut inertia = r.matrix() * local * r.matrix().transpose();
            let mut armature = Vec::new();
            for j in joints.iter().filter(|j| j.child == i || j.parent == i) {
                let a = if j.child == i {
                    j.axis.into_inner()
                } else {
                    j.origin.rotation * j.axis.into_inner()
                };
                let part = a * a.transpose() * armature_kg_m2(cfg.joints[j.order].servo);
                inertia += part;
                armature.push((j.order, part));
            }
            let mut colliders = Vec::new();
            for c in &u.collision {
                let o = origin(&c.origin);
                let shape = match &c.geometry {
                    urdf_rs::Geometry::Box { size } => Shape::Cuboid(Vector3::from(size.0) * 0.5),
                    urdf_rs::Geometry::Sphere { radius } => Shape::Ball(*radius),
                    urdf_rs::Geometry::Cylinder { radius, length } => Shape::Cylinder {
                        radius: *radius,
                        half_length: 0.5 * length,
                    },
                    other => {
                        return Err(SimError::Model(format!(
                            "link \"{name}\": collision geometry {other:?} is not supported (box, sphere, cylinder)"
                        )))
                    }
                };
                // The sole box: shorten it from below by the pad thickness, the pads fill the gap.
                let (o, shape) = match (c.name.as_deref(), shape) {
                    (Some("sole"), Shape::Cuboid(h)) => {
                        let t = PAD_THICKNESS_M;
                        let h2 = Vector3::new(h.x, h.y, h.z - 0.5 * t);
                        let o2 = Isometry3::from_parts(
                            Translation3::from(o.translation.vector + o.rotation * Vector3::new(0.0, 0.0, 0.5 * t)),
                            o.rotation,
                        );
                        (o2, Shape::Cuboid(h2))
                    }
                    (_, s) => (o, s),
                };
                colliders.push(ColliderSpec { origin: o, shape });
            }
            let group = if left.contains(&i) {
                BodyGroup::LeftLeg
            } else if right.contains(&i) {
                BodyGroup::RightLeg
            } else {
                BodyGroup::Upper
            };
            links.push(LinkSpec {
                name: name.clone(),
                parent_joint: joints.iter().position(|j| j.child == i),
                mass: inertial.mass.value,
                com: Point3::from(io.translation.vector),
                inertia,
                armature,
                colliders,
                group,
            });
        }

        let mut by_order = [usize::MAX; JOINT_COUNT];
        for (i, j) in joints.iter().enumerate() {
            by_order[j.order] = i;
        }
        if let Some(missing) = by_order.iter().position(|&i| i == usize::MAX) {
            return Err(SimError::Model(format!(
                "joint \"{}\" of marta.toml is not reachable from the URDF root",
                cfg.joints[missing].name
            )));
        }

        // Pads sit on the sole plane: the bottom of the link's "sole" box.
        let sole_z = |link: &str| -> Result<f64, SimError> {
            let u = cfg
                .urdf
                .link(link)
                .ok_or_else(|| SimError::Model(format!("no link \"{link}\"")))?;
            u.collision
                .iter()
                .find(|c| c.name.as_deref() == Some("sole"))
                .and_then(|c| match &c.geometry {
                    urdf_rs::Geometry::Box { size } => Some(c.origin.xyz.0[2] - 0.5 * size.0[2]),
                    _ => None,
                })
                .ok_or_else(|| {
                    SimError::Model(format!(
                        "link \"{link}\" carries pads but has no <collision name=\"sole\"> box"
                    ))
                })
        };
        let mut pads: [[PadSpec; FOOT_SENSOR_COUNT]; 2] = std::array::from_fn(|_| {
            std::array::from_fn(|_| PadSpec {
                link: 0,
                centre: Point3::origin(),
            })
        });
        for board in &cfg.feet {
            let side = usize::from(board.side == Side::Right);
            for (s, sensor) in board.sensors.iter().enumerate() {
                let link = link_index(&sensor.link)
                    .ok_or_else(|| SimError::Model(format!("pad \"{}\": no link \"{}\"", sensor.name, sensor.link)))?;
                let [x, y] = sensor.position_m;
                pads[side][s] = PadSpec {
                    link,
                    centre: Point3::new(x, y, sole_z(&sensor.link)?),
                };
            }
        }
        let imu_link =
            link_index(&cfg.imu.link).ok_or_else(|| SimError::Model(format!("imu: no link \"{}\"", cfg.imu.link)))?;
        let [r, p, y] = cfg.imu.mounting_rpy_rad;
        let imu_pose = Isometry3::from_parts(
            Translation3::from(Vector3::from(cfg.imu.position_m)),
            UnitQuaternion::from_euler_angles(r, p, y),
        );
        let fall_links = cfg
            .fall_links
            .iter()
            .map(|n| link_index(n).ok_or_else(|| SimError::Model(format!("fall link \"{n}\" not in the URDF"))))
            .collect::<Result<_, _>>()?;
        let mass = links.iter().map(|l| l.mass).sum();
        // Links come parents first, so one pass per joint marks a link when it is the
        // joint's child or its parent link is marked.
        let child_side = joints
            .iter()
            .map(|j| {
                let mut side = vec![false; links.len()];
                for l in 0..links.len() {
                    side[l] = l == j.child || links[l].parent_joint.is_some_and(|pj| side[joints[pj].parent]);
                }
                side
            })
            .collect();
        Ok(RobotModel {
            links,
            joints,
            by_order,
            pads,
            imu: (imu_link, imu_pose),
            fall_links,
            mass,
            child_side,
        })
    }

    /// Whether `link` is on the child side of joint `joint` (an index into `joints`): moved
    /// by it.
    pub fn moves(&self, joint: usize, link: usize) -> bool {
        self.child_side[joint][link]
    }

    /// World pose of every link for a root pose and joint angles (joint order).
    pub fn forward_kinematics(&self, root: &Isometry3<f64>, q: &[f64; JOINT_COUNT]) -> Vec<Isometry3<f64>> {
        let mut poses = vec![*root; self.links.len()];
        for j in &self.joints {
            let rot = UnitQuaternion::from_axis_angle(&j.axis, q[j.order]);
            poses[j.child] = poses[j.parent] * j.origin * Isometry3::from_parts(Translation3::identity(), rot);
        }
        poses
    }

    /// Lowest point of any pad (bottom face corners) for the given link poses, m.
    pub fn lowest_pad_z(&self, poses: &[Isometry3<f64>]) -> f64 {
        let h = PAD_HALF_SIDE_M;
        self.pads
            .iter()
            .flatten()
            .flat_map(|p| {
                [(-h, -h), (-h, h), (h, -h), (h, h)]
                    .map(|(dx, dy)| (poses[p.link] * Point3::new(p.centre.x + dx, p.centre.y + dy, p.centre.z)).z)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// Root pose that puts the robot at `q` with its lowest pad on the ground (z = 0),
    /// pelvis above the origin, facing +x.
    pub fn standing_root(&self, q: &[f64; JOINT_COUNT]) -> Isometry3<f64> {
        let poses = self.forward_kinematics(&Isometry3::identity(), q);
        let z = -self.lowest_pad_z(&poses);
        Isometry3::translation(0.0, 0.0, z)
    }

    /// Centre of mass of the whole robot for the given link poses, m (world).
    pub fn com(&self, poses: &[Isometry3<f64>]) -> Point3<f64> {
        let mut acc = Vector3::zeros();
        for (l, p) in self.links.iter().zip(poses) {
            acc += (p * l.com).coords * l.mass;
        }
        Point3::from(acc / self.mass)
    }

    /// The link a joint moves, by the joint's Table-2 name.
    pub fn joint_child(&self, joint: &str) -> Result<usize, SimError> {
        self.joints
            .iter()
            .find(|j| j.name == joint)
            .map(|j| j.child)
            .ok_or_else(|| SimError::Model(format!("the model has no joint \"{joint}\"")))
    }

    /// The kicking (right) foot's links, ankle and toe: where foot-ball distances are
    /// measured (the training environment and the evaluation share this).
    pub fn right_foot_links(&self) -> Result<[usize; 2], SimError> {
        Ok([
            self.joint_child("RightAnkleRoll")?,
            self.joint_child("RightFingersPitch")?,
        ])
    }

    /// `(link, height)` of each fall link standing at pose `q` (thesis 4.6.1.5: a fall is
    /// a fall link below a fraction of this).
    pub fn fall_heights(&self, q: &[f64; JOINT_COUNT]) -> Vec<(usize, f64)> {
        let stand = self.forward_kinematics(&self.standing_root(q), q);
        self.fall_links.iter().map(|&l| (l, stand[l].translation.z)).collect()
    }

    /// Index of a link by name.
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.links.iter().position(|l| l.name == name)
    }
}
