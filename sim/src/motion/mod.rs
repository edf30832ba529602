//! Reference motions: a human kick made into a motion Marta can imitate (thesis 4.3, 4.5).
//!
//! ```text
//!  humanoid3d_kick.txt ─┐ deepmimic::load_*            ┌─ retarget (Procedure-2, thesis 4.5.2, 5.3):
//!  (DeepMimic, y up)    ├──────────────► KeypointClip ─┤    mirror a left-footed kick, rotate to the
//!  joints1_rot_output ──┘ soccerkicks::load_*          │    player-ball line, scale to Marta, pelvis
//!  (HMMR 25, camera)       (z up, x fwd, m, s)          │    travel 0 -> 0.5 m, pelvis on Marta's
//!                                                      │  ik (Procedure-1): joint angles, joint order
//!                                                      └─► ReferenceMotion: sample(t) (Eq. 23-24),
//!                                                           loops with the pelvis offset, JSON
//! ```
//!
//! * [`keypoints`]: the common clip type, [`Keypoint`] names and what each is on Marta.
//! * [`deepmimic`]: DeepMimic skeleton + motion files, their forward kinematics.
//! * [`soccerkicks`]: the SoccerKicks/HMMR `joints1_rot_output.json` format (read and write).
//! * [`retarget`]: Procedure-2 and the whole pipeline ([`retarget::retarget`]).
//! * [`ik`]: Procedure-1, human key points to Marta's joint angles.
//! * [`reference`]: [`ReferenceMotion`], interpolation, looping, JSON.
//! * [`replay`]: kinematic replay of a reference on [`crate::SimRobot`].
//! * [`zmp`]: the zero-moment point of a motion (its dynamic balance).
//!
//! Frames: world z up, x forward (the player-ball line after retargeting), y left; SI
//! units, radians. Joint angles are in THE joint order of `marta.toml`.

pub mod balance;
pub mod deepmimic;
pub mod events;
pub mod ik;
pub mod keypoints;
pub mod landmarks;
pub mod reference;
pub mod replay;
pub mod retarget;
pub mod soccerkicks;
pub mod zmp;

pub use keypoints::{Keypoint, KeypointClip, KEYPOINT_COUNT};
pub use reference::{ReferenceMotion, ReferenceSample};
pub use retarget::{retarget, RetargetOptions};

/// Errors of loading and retargeting a motion. Each says which file, frame or joint.
#[derive(Debug, thiserror::Error)]
pub enum MotionError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What the OS said.
        source: std::io::Error,
    },
    /// The text is not JSON, or not JSON of the expected shape.
    #[error("{what}: {message}")]
    Json {
        /// Which file or document.
        what: String,
        /// The parser's message.
        message: String,
    },
    /// The file parses but its content is not what the format says.
    #[error("{what}: {message}")]
    Format {
        /// Which file or document (and where in it).
        what: String,
        /// What is wrong.
        message: String,
    },
    /// The clip cannot be retargeted (too short, degenerate, non-finite).
    #[error("clip \"{clip}\": {message}")]
    Retarget {
        /// The clip id.
        clip: String,
        /// What is wrong.
        message: String,
    },
    /// Marta's model lacks a joint or link that retargeting needs.
    #[error("robot model: {0}")]
    Model(String),
    /// A reference motion does not fit this robot configuration.
    #[error("reference motion \"{clip}\" does not fit this robot: {message}")]
    Mismatch {
        /// The clip id.
        clip: String,
        /// What differs.
        message: String,
    },
}

impl MotionError {
    pub(crate) fn format(what: impl Into<String>, message: impl Into<String>) -> Self {
        MotionError::Format {
            what: what.into(),
            message: message.into(),
        }
    }

    pub(crate) fn json(what: impl Into<String>, e: impl std::fmt::Display) -> Self {
        MotionError::Json {
            what: what.into(),
            message: e.to_string(),
        }
    }
}

/// Read a text file, naming it in the error.
pub fn read_text(path: &std::path::Path) -> Result<String, MotionError> {
    std::fs::read_to_string(path).map_err(|source| MotionError::Io {
        path: path.display().to_string(),
        source,
    })
}

/// Which kind of file a motion file is, judged by its content.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClipFormat {
    /// A DeepMimic motion (`{"Loop": .., "Frames": [[..]]}`).
    DeepMimic,
    /// A SoccerKicks `joints1_rot_output.json` (`{"frame_Count": N, "frame_0000": {..}}`).
    SoccerKicks,
}

/// Tell a DeepMimic motion from a SoccerKicks joints file by their top-level keys.
pub fn detect_format(text: &str, what: &str) -> Result<ClipFormat, MotionError> {
    let v: serde_json::Value = serde_json::from_str(text).map_err(|e| MotionError::json(what, e))?;
    let obj = v
        .as_object()
        .ok_or_else(|| MotionError::format(what, "the top level is not a JSON object"))?;
    if obj.contains_key("Frames") {
        Ok(ClipFormat::DeepMimic)
    } else if obj.contains_key("frame_Count") || obj.contains_key("frame_0000") {
        Ok(ClipFormat::SoccerKicks)
    } else {
        Err(MotionError::format(
            what,
            "neither a DeepMimic motion (key \"Frames\") nor a SoccerKicks joints file (key \"frame_Count\")",
        ))
    }
}
