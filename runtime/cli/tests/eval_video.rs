//! Pictures of simulated kicks: `marta eval --video` (one animation per episode),
//! `marta log render --out kick.mp4` (the MP4's boxes walked: one H.264 IDR sample per
//! frame, the frame size in its sample entry), and `marta eval --foxglove` (a WebSocket
//! client decodes the live channels, the ball included, while the episodes run).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[path = "support/live.rs"]
mod live;
use live::LiveClient;

fn marta() -> Command {
    Command::new(env!("CARGO_BIN_EXE_marta"))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Image descriptors of a GIF89a with a global colour table, by walking its blocks.
fn gif_frames(g: &[u8]) -> usize {
    assert_eq!(&g[..6], b"GIF89a");
    assert_eq!(g[10] & 0x80, 0x80, "a global colour table");
    let mut at = 13 + 3 * (2usize << (g[10] & 7));
    let skip = |mut at: usize| {
        while g[at] != 0 {
            at += 1 + g[at] as usize;
        }
        at + 1
    };
    let mut frames = 0;
    loop {
        match g[at] {
            0x21 => at = skip(at + 2),
            0x2C => {
                frames += 1;
                at = skip(at + 11);
            }
            0x3B => return frames,
            b => panic!("byte {b:#x} at {at} starts no GIF block"),
        }
    }
}

#[test]
fn eval_video_writes_one_animation_per_episode_with_the_ball() {
    let dir = tempfile::tempdir().unwrap();
    let videos = dir.path().join("videos");
    let out = marta()
        .args([
            "eval",
            "--episodes",
            "2",
            "--threads",
            "2",
            "--seconds",
            "1.0",
            "--ramp",
            "0.3",
        ])
        .args([
            "--hold",
            "0.2",
            "--video-every",
            "5",
            "--video-panel",
            "120",
            "--json",
            "--policy",
        ])
        .arg(root().join("policies/kick.onnx"))
        .arg("--video")
        .arg(&videos)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let list = v["videos"].as_array().unwrap();
    assert_eq!(list.len(), 2, "{v}");
    for (i, m) in v["per_episode"].as_array().unwrap().iter().enumerate() {
        let vid = &list[i];
        let path = videos.join(format!("episode_{i:04}.gif"));
        assert_eq!(vid["out"], path.display().to_string());
        let cycles = 1
            + m["ramp_cycles"].as_u64().unwrap()
            + m["policy_cycles"].as_u64().unwrap()
            + m["hold_cycles"].as_u64().unwrap();
        let records = vid["records"].as_u64().unwrap();
        assert!(
            records + 2 >= cycles && records <= cycles + 2,
            "{records} records of {cycles} cycles"
        );
        assert_eq!(
            vid["with_ball"], vid["frames"],
            "every frame of a simulated run has the ball"
        );
        let g = std::fs::read(&path).unwrap();
        assert_eq!(gif_frames(&g) as u64, records.div_ceil(5), "one frame per 5 cycles");
    }
}

/// The boxes of an ISO BMFF byte range: `(type, body)`.
fn boxes(b: &[u8]) -> Vec<(String, &[u8])> {
    let mut out = Vec::new();
    let mut at = 0;
    while at + 8 <= b.len() {
        let size = u32::from_be_bytes(b[at..at + 4].try_into().unwrap()) as usize;
        assert!(size >= 8 && at + size <= b.len(), "box at {at} of size {size}");
        out.push((
            String::from_utf8_lossy(&b[at + 4..at + 8]).into_owned(),
            &b[at + 8..at + size],
        ));
        at += size;
    }
    assert_eq!(at, b.len(), "boxes fill their parent");
    out
}

fn child<'a>(b: &'a [u8], name: &str) -> &'a [u8] {
    boxes(b)
        .into_iter()
        .find(|(t, _)| t == name)
        .unwrap_or_else(|| panic!("no {name} box"))
        .1
}

#[test]
fn log_render_writes_an_mp4_of_h264_intra_frames() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("kick.log");
    let out = marta()
        // The whole kick (a begun kick is finished: 2.83 s), hung from the pelvis: the SAC
        // kick falls in its settle on most seeds, and this test is about the rendering.
        .args(["run", "--seconds", "3", "--ramp", "0.3", "--dry-run", "--policy"])
        .arg(root().join("policies/kick.onnx"))
        .arg("--log")
        .arg(&log)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let mp4 = dir.path().join("kick.mp4");
    let out = marta()
        .args(["log", "render", "--every", "4", "--panel", "100", "--json"])
        .arg(&log)
        .arg("--out")
        .arg(&mp4)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["format"], "mp4", "{v}");
    let frames = v["frames"].as_u64().unwrap() as usize;
    let (w, h) = (v["width_px"].as_u64().unwrap(), v["height_px"].as_u64().unwrap());
    assert_eq!((w, h), (200, 140));
    assert!(frames > 5, "{v}");

    let bytes = std::fs::read(&mp4).unwrap();
    let top = boxes(&bytes);
    let names: Vec<&str> = top.iter().map(|(t, _)| t.as_str()).collect();
    assert_eq!(&names[..3], ["ftyp", "moov", "mdat"], "fast start: moov before mdat");
    let mdat = top[2].1;
    let stbl = child(
        child(child(child(child(top[1].1, "trak"), "mdia"), "minf"), "stbl"),
        "stsd",
    );
    // stsd: version/flags, entry count, then the avc1 sample entry.
    let entries = boxes(&stbl[8..]);
    assert_eq!(entries[0].0, "avc1");
    let avc1 = entries[0].1;
    // VisualSampleEntry: 6 reserved + 2 data ref + 16 predefined/reserved, then width, height.
    assert_eq!(u16::from_be_bytes([avc1[24], avc1[25]]) as u64, w);
    assert_eq!(u16::from_be_bytes([avc1[26], avc1[27]]) as u64, h);
    let avcc = child(&avc1[78..], "avcC");
    assert_eq!(avcc[0], 1, "avcC version");
    let stbl = child(child(child(child(top[1].1, "trak"), "mdia"), "minf"), "stbl");
    let stsz = child(stbl, "stsz");
    let count = u32::from_be_bytes(stsz[8..12].try_into().unwrap()) as usize;
    assert_eq!(count, frames, "one sample per frame");
    let sizes: Vec<usize> = (0..count)
        .map(|k| u32::from_be_bytes(stsz[12 + 4 * k..16 + 4 * k].try_into().unwrap()) as usize)
        .collect();
    assert_eq!(sizes.iter().sum::<usize>(), mdat.len(), "the samples fill mdat");
    // Each sample: length-prefixed NAL units, one of them an IDR slice (type 5) of at
    // least the frame's PCM size (1.5 bytes per pixel).
    let mut at = 0;
    let mut first_idr: Option<Vec<u8>> = None;
    for s in sizes {
        let sample = &mdat[at..at + s];
        let mut p = 0;
        let mut idr = 0;
        while p + 4 <= sample.len() {
            let n = u32::from_be_bytes(sample[p..p + 4].try_into().unwrap()) as usize;
            if sample[p + 4] & 0x1f == 5 {
                idr = n;
                first_idr.get_or_insert_with(|| sample[p + 4..p + 4 + n].to_vec());
            }
            p += 4 + n;
        }
        assert_eq!(p, sample.len(), "NAL lengths fill the sample");
        assert!(idr as u64 >= w * h * 3 / 2, "an IDR slice of {idr} bytes");
        at += s;
    }
    // Decode the first picture's luma (H.264 7.3.5: an I slice of I_PCM macroblocks, each
    // mb_type ue(v) 25 = 0b000011010, zero bits to the byte, 256 luma and 2 x 64 chroma
    // samples; from the second on each starts byte-aligned, so with 0x0D 0x00): white
    // background (235), black outlines and text (16), the orange ball (Y 147).
    let nal = first_idr.unwrap();
    let (mw, mh) = (w.div_ceil(16) as usize, h.div_ceil(16) as usize);
    let n = mw * mh;
    const MB: usize = 2 + 384;
    let o = (0..nal.len())
        .find(|&o| (0..n - 1).all(|j| nal.get(o + j * MB..o + j * MB + 2) == Some(&[0x0D, 0x00][..])))
        .expect("the I_PCM macroblocks");
    let mut luma = vec![0u8; mw * 16 * mh * 16];
    for m in 0..n {
        let start = if m == 0 { o - 384 } else { o + (m - 1) * MB + 2 };
        let (mx, my) = (m % mw, m / mw);
        for r in 0..16 {
            let row = (my * 16 + r) * mw * 16 + mx * 16;
            luma[row..row + 16].copy_from_slice(&nal[start + 16 * r..start + 16 * r + 16]);
        }
    }
    let count = |y: u8| {
        (0..h as usize)
            .flat_map(|r| (0..w as usize).map(move |c| (r, c)))
            .filter(|&(r, c)| luma[r * mw * 16 + c].abs_diff(y) <= 1)
            .count()
    };
    let px = (w * h) as usize;
    assert!(count(235) > px / 2, "white background: {} of {px}", count(235));
    assert!(count(16) > 100, "black outlines: {}", count(16));
    assert!(count(147) > 150, "the orange ball: {}", count(147));
}

#[test]
fn eval_foxglove_serves_the_episodes_with_the_ball() {
    let mut child = marta()
        .args([
            "eval",
            "--episodes",
            "3",
            "--threads",
            "1",
            "--seconds",
            "1.0",
            "--ramp",
            "0.3",
        ])
        .args(["--hold", "0.2", "--json", "--foxglove", "127.0.0.1:0", "--policy"])
        .arg(root().join("policies/kick.onnx"))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let (mut live, _) = LiveClient::connect(&mut child);
    let mut decoded: BTreeMap<String, usize> = BTreeMap::new();
    let mut ball_source = String::new();
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(30) {
        if decoded.len() == 10 && decoded.values().all(|n| *n >= 5) {
            break;
        }
        let Some(d) = live.next() else { continue };
        if d.topic == "/ball" {
            assert_eq!(d.schema_name, "foxglove.SceneUpdate");
            let e = d.message.get_field_by_name("entities").unwrap();
            let e = e.as_list().unwrap()[0].as_message().unwrap().clone();
            assert_eq!(e.get_field_by_name("frame_id").unwrap().as_str(), Some("sim_world"));
            let meta = e.get_field_by_name("metadata").unwrap();
            let kv = meta.as_list().unwrap()[0].as_message().unwrap().clone();
            ball_source = kv.get_field_by_name("value").unwrap().as_str().unwrap().to_string();
        }
        *decoded.entry(d.topic).or_default() += 1;
    }
    live.close();
    assert_eq!(decoded.len(), 10, "every channel delivered: {decoded:?}");
    assert!(decoded.values().all(|n| *n >= 5), "{decoded:?}");
    assert!(ball_source.contains("simulator truth"), "{ball_source}");
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["episodes"], 3, "{v}");
    assert!(v["foxglove"].as_str().unwrap().starts_with("ws://127.0.0.1:"), "{v}");
}
