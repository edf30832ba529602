//! `marta log export --mcap` read back as a Foxglove user's tools would: with the `mcap`
//! crate's reader (not the SDK that wrote it), every message decoded against the protobuf
//! schema the file carries (`prost-reflect`), zstd chunks, metadata and attachments.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::process::Command;

use prost_reflect::{DescriptorPool, DynamicMessage, ReflectMessage, Value};

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn field<'a>(m: &'a DynamicMessage, name: &str) -> std::borrow::Cow<'a, Value> {
    m.get_field_by_name(name)
        .unwrap_or_else(|| panic!("{} has no field {name}", m.descriptor().full_name()))
}

fn f64_of(m: &DynamicMessage, name: &str) -> f64 {
    field(m, name)
        .as_f64()
        .unwrap_or_else(|| panic!("{name} is not a double"))
}

type Iso = nalgebra::Isometry3<f64>;

/// A pose of a decoded message: its `translation` and `rotation` fields (a FrameTransform),
/// or with `rot` empty a `foxglove.Pose` in field `pos` (`position`, `orientation`).
fn iso(m: &DynamicMessage, pos: &str, rot: &str) -> Iso {
    let (t, q) = if rot.is_empty() {
        let p = field(m, pos).as_message().unwrap().clone();
        (
            field(&p, "position").as_message().unwrap().clone(),
            field(&p, "orientation").as_message().unwrap().clone(),
        )
    } else {
        (
            field(m, pos).as_message().unwrap().clone(),
            field(m, rot).as_message().unwrap().clone(),
        )
    };
    Iso::from_parts(
        nalgebra::Translation3::new(f64_of(&t, "x"), f64_of(&t, "y"), f64_of(&t, "z")),
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            f64_of(&q, "w"),
            f64_of(&q, "x"),
            f64_of(&q, "y"),
            f64_of(&q, "z"),
        )),
    )
}

#[test]
fn mcap_export_is_foxglove_native_and_decodes_against_its_schemas() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("kick.log");
    // The shipped kick, whole (a begun kick is finished): it stays upright through it and
    // moves the ball (the SAC kick.onnx leans past 50 deg in its settle on most seeds).
    let policy = root().join("policies/kick-video.onnx");
    let out = marta()
        .args(["run", "--ramp", "0.3", "--policy"])
        .arg(&policy)
        .arg("--log")
        .arg(&log)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mcap_path = dir.path().join("kick.mcap");
    let out = marta()
        .args(["log", "export"])
        .arg(&log)
        .arg("--mcap")
        .arg(&mcap_path)
        .arg("--policy")
        .arg(&policy)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let records = marta_runtime::recorder::read_log(&log).unwrap().records;
    let bytes = std::fs::read(&mcap_path).unwrap();

    // Every chunk is zstd.
    let mut chunks = 0;
    for rec in mcap::read::LinearReader::new(&bytes).unwrap() {
        if let mcap::records::Record::Chunk { header, .. } = rec.unwrap() {
            assert_eq!(header.compression, "zstd");
            chunks += 1;
        }
    }
    assert!(chunks > 0, "no chunks");

    // Every message decodes against its channel's schema.
    let cfg = marta_config::load(marta_config::default_config_path()).unwrap();
    let names: Vec<String> = cfg.joints.iter().map(|j| j.name.clone()).collect();
    let links: BTreeSet<String> = cfg.urdf.robot.links.iter().map(|l| l.name.clone()).collect();
    let mut per_topic: BTreeMap<String, usize> = BTreeMap::new();
    let mut pools: BTreeMap<u16, DescriptorPool> = BTreeMap::new();
    let mut last_t = 0;
    // Per log time: the root's world pose (/tf), the world -> sim_world -> ball chain
    // (/sim/tf) and the ball sphere (/ball).
    let mut root_at: BTreeMap<u64, Iso> = BTreeMap::new();
    let mut sim_at: BTreeMap<u64, (Iso, Iso)> = BTreeMap::new();
    let mut ball_at: BTreeMap<u64, (Iso, f64)> = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().expect("every channel has a schema");
        assert_eq!(schema.encoding, "protobuf", "{}", m.channel.topic);
        assert_eq!(m.channel.message_encoding, "protobuf");
        let pool = pools
            .entry(schema.id)
            .or_insert_with(|| DescriptorPool::decode(schema.data.as_ref()).expect("a FileDescriptorSet"));
        let desc = pool
            .get_message_by_name(&schema.name)
            .expect("the schema names its message");
        let msg = DynamicMessage::decode(desc, m.data.as_ref())
            .unwrap_or_else(|e| panic!("{} does not decode as {}: {e}", m.channel.topic, schema.name));
        *per_topic.entry(m.channel.topic.clone()).or_default() += 1;
        assert!(m.log_time >= last_t || m.channel.topic != "/tf", "time goes forward");
        match m.channel.topic.as_str() {
            "/joint_states" | "/joint_targets" => {
                assert_eq!(schema.name, "foxglove.JointStates");
                let joints = field(&msg, "joints");
                let got: Vec<String> = joints
                    .as_list()
                    .unwrap()
                    .iter()
                    .map(|j| field(j.as_message().unwrap(), "name").as_str().unwrap().to_string())
                    .collect();
                assert_eq!(got, names, "joint names in the joint order");
            }
            "/tf" => {
                last_t = m.log_time;
                assert_eq!(schema.name, "foxglove.FrameTransforms");
                let tfs = field(&msg, "transforms");
                let mut children = BTreeSet::new();
                for t in tfs.as_list().unwrap() {
                    let t = t.as_message().unwrap();
                    children.insert(field(t, "child_frame_id").as_str().unwrap().to_string());
                    if field(t, "parent_frame_id").as_str() == Some("world") {
                        root_at.insert(m.log_time, iso(t, "translation", "rotation"));
                    }
                    let rot = field(t, "rotation");
                    let q = rot.as_message().unwrap();
                    let n: f64 = ["x", "y", "z", "w"].iter().map(|k| f64_of(q, k).powi(2)).sum();
                    assert!((n - 1.0).abs() < 1e-6, "unit rotation, got |q|^2 = {n}");
                }
                assert_eq!(children, links, "one transform per URDF link");
            }
            "/sim/tf" => {
                assert_eq!(schema.name, "foxglove.FrameTransforms");
                let tfs = field(&msg, "transforms");
                let tfs = tfs.as_list().unwrap();
                let pairs: Vec<(String, String)> = tfs
                    .iter()
                    .map(|t| {
                        let t = t.as_message().unwrap();
                        let s = |k: &str| field(t, k).as_str().unwrap().to_string();
                        (s("parent_frame_id"), s("child_frame_id"))
                    })
                    .collect();
                assert_eq!(
                    pairs,
                    [
                        ("world".into(), "sim_world".into()),
                        ("sim_world".into(), "ball".into())
                    ]
                );
                let t = |k: usize| iso(tfs[k].as_message().unwrap(), "translation", "rotation");
                sim_at.insert(m.log_time, (t(0), t(1)));
            }
            "/ball" => {
                assert_eq!(schema.name, "foxglove.SceneUpdate");
                let e = field(&msg, "entities");
                let e = e.as_list().unwrap()[0].as_message().unwrap().clone();
                assert_eq!(field(&e, "frame_id").as_str(), Some("sim_world"));
                assert_eq!(field(&e, "id").as_str(), Some("ball"));
                let meta = field(&e, "metadata");
                let kv = meta.as_list().unwrap()[0].as_message().unwrap().clone();
                assert_eq!(field(&kv, "key").as_str(), Some("source"));
                assert!(field(&kv, "value").as_str().unwrap().contains("simulator truth"));
                let sp = field(&e, "spheres");
                let sp = sp.as_list().unwrap()[0].as_message().unwrap().clone();
                let size = field(&sp, "size");
                let d = f64_of(size.as_message().unwrap(), "x");
                ball_at.insert(m.log_time, (iso(&sp, "pose", ""), d));
            }
            "/imu" => {
                let o = field(&msg, "orientation");
                let q = o.as_message().unwrap();
                // Upright: the sensor's z axis within 30 deg of the world's (the kick turns
                // the robot about the vertical, by up to 85 deg, so w alone says nothing).
                // x, y, z, w are Foxglove's fields (w last in its order).
                let (x, y, w) = (f64_of(q, "x"), f64_of(q, "y"), f64_of(q, "w"));
                let n = (x * x + y * y + f64_of(q, "z").powi(2) + w * w).sqrt();
                assert!((n - 1.0).abs() < 1e-3, "a unit quaternion: |q| = {n}");
                let cos_tilt = 1.0 - 2.0 * (x * x + y * y);
                assert!(
                    cos_tilt > 30f64.to_radians().cos(),
                    "an upright robot: cos(tilt) {cos_tilt}"
                );
            }
            _ => {}
        }
    }
    let topics: Vec<&str> = per_topic.keys().map(String::as_str).collect();
    for t in [
        "/tf",
        "/joint_states",
        "/joint_targets",
        "/imu",
        "/feet",
        "/guard",
        "/timing",
        "/policy",
        "/sim/tf",
        "/ball",
    ] {
        assert!(topics.contains(&t), "missing {t}: {topics:?}");
        assert_eq!(per_topic[t], records.len(), "{t}: one message per cycle");
    }
    // The ball is where the simulator had it relative to its root: composed from the
    // export's frames (world -> root of /tf, world -> sim_world -> ball of /sim/tf, the
    // sphere of /ball), against the log's truth; a 0.22 m sphere.
    for r in &records {
        let t = r
            .sim_truth
            .expect("a simulated run's record carries the simulator's truth");
        let pose = |p: [f32; 7]| {
            let v = p.map(f64::from);
            Iso::from_parts(
                nalgebra::Translation3::new(v[0], v[1], v[2]),
                nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(v[3], v[4], v[5], v[6])),
            )
        };
        let want = pose(t.root).inverse() * pose(t.ball.unwrap());
        let (world_sim, sim_ball) = sim_at[&r.t_ns];
        let (sphere, d) = ball_at[&r.t_ns];
        assert!((d - 0.22).abs() < 1e-6, "ball diameter {d}");
        for ball in [world_sim * sim_ball, world_sim * sphere] {
            let got = root_at[&r.t_ns].inverse() * ball;
            let e = (got.translation.vector - want.translation.vector).norm();
            assert!(e < 1e-4, "cycle {}: the ball is {e} m off", r.cycle);
        }
    }
    // Kicked: the ball moved in the world during the run.
    let b = |r: &marta_runtime::recorder::Record| r.sim_truth.unwrap().ball.unwrap();
    let moved = (0..3)
        .map(|k| (b(records.last().unwrap())[k] - b(&records[0])[k]).powi(2))
        .sum::<f32>();
    assert!(moved.sqrt() > 0.01, "the ball moved {} m", moved.sqrt());

    // Metadata and attachments.
    let summary = mcap::read::Summary::read(&bytes).unwrap().expect("a summary section");
    let attached: BTreeMap<String, Vec<u8>> = summary
        .attachment_indexes
        .iter()
        .map(|i| {
            let a = mcap::read::attachment(&bytes, i).unwrap();
            (a.name, a.data.into_owned())
        })
        .collect();
    assert_eq!(attached["marta.toml"], cfg.source_text.as_bytes());
    assert!(attached.keys().any(|k| k.ends_with(".urdf")), "{:?}", attached.keys());
    let contract: serde_json::Value = serde_json::from_slice(&attached["policy-contract.json"]).unwrap();
    assert_eq!(contract["marta.robot_hash"], marta_runtime::contract::robot_hash(&cfg));
    let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
    assert_eq!(meta.name, "marta.run");
    assert_eq!(meta.metadata["records"], records.len().to_string());

    // The same log animated, with the reference the policy was trained on ghosted.
    let gif = dir.path().join("kick.gif");
    let out = marta()
        .args(["log", "render"])
        .arg(&log)
        .arg("--out")
        .arg(&gif)
        .arg("--reference")
        .arg(root().join("sim/data/motion/kick_ref.json"))
        .args(["--every", "10", "--panel", "120"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let g = std::fs::read(&gif).unwrap();
    assert_eq!(&g[..6], b"GIF89a");
    assert_eq!(*g.last().unwrap(), 0x3B, "GIF trailer");
    assert_eq!(gif_frames(&g), records.len().div_ceil(10), "one frame per 10 cycles");
}

/// Image descriptors of a GIF89a with a 256-colour global table, by walking its blocks.
fn gif_frames(g: &[u8]) -> usize {
    assert_eq!(g[10] & 0x80, 0x80, "a global colour table");
    let mut at = 13 + 3 * (2usize << (g[10] & 7));
    let skip_sub_blocks = |mut at: usize| {
        while g[at] != 0 {
            at += 1 + g[at] as usize;
        }
        at + 1
    };
    let mut frames = 0;
    loop {
        match g[at] {
            0x21 => at = skip_sub_blocks(at + 2),
            0x2C => {
                frames += 1;
                assert_eq!(g[at + 9] & 0x80, 0, "no local colour table");
                at = skip_sub_blocks(at + 11);
            }
            0x3B => return frames,
            b => panic!("byte {b:#x} at {at} starts no GIF block"),
        }
    }
}
