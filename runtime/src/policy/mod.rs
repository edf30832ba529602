//! The policy runner: an exported ONNX actor, checked against the robot's contract,
//! run once per cycle.
//!
//! Loading follows tract's minimal path once at start-up: parse the ONNX file, read the
//! contract from its metadata (`metadata_props`), refuse a
//! mismatch with the robot config (before torque is ever enabled), fix the input to
//! `[1, OBS_SIZE]` f32, check the output is `[1, ACTION_SIZE]`, optimise, make runnable.
//!
//! Running: tract allocates each operator's output tensor on every run, so the cycle
//! does not call tract when it can avoid it. A graph made of the ops policy exporters
//! write (dense layers, activations, element-wise arithmetic, clip, gather, concat,
//! shape ops: an SB3 or rlkit actor, or a residual policy with its reference prior) is
//! compiled into [`native::NativeGraph`], a preallocated evaluator built from the same
//! ONNX weights and checked against tract at load time on random observations (max abs
//! difference <= 1e-5, else the policy is refused). Other graphs run on tract
//! (allocating), and [`Policy::allocation_free`] says so.

pub mod native;

use std::path::{Path, PathBuf};

use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

use crate::contract::{Contract, ContractError, ACTION_SIZE, OBS_SIZE};

pub use native::{NativeGraph, MAX_WIDTH};

/// Agreement required between the native evaluator and tract at load time.
pub const PARITY_TOLERANCE: f32 = 1e-5;

/// Why a policy was refused.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The file could not be read.
    #[error("cannot read policy {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The file is not a loadable ONNX model.
    #[error("policy {path} is not a valid ONNX model: {message}")]
    Onnx {
        /// File.
        path: PathBuf,
        /// tract's message.
        message: String,
    },
    /// The contract metadata is missing or malformed.
    #[error("policy {path}: {source}")]
    Metadata {
        /// File.
        path: PathBuf,
        /// What is wrong.
        source: ContractError,
    },
    /// The policy was trained for another robot, layout or rate.
    #[error("policy {path} does not match this robot:\n{}", .differences.iter().map(|d| format!("  - {d}")).collect::<Vec<_>>().join("\n"))]
    Mismatch {
        /// File.
        path: PathBuf,
        /// Every difference.
        differences: Vec<String>,
    },
    /// Input or output shape is not the contract's.
    #[error("policy {path}: {what}")]
    Shape {
        /// File.
        path: PathBuf,
        /// What is wrong.
        what: String,
    },
    /// Inference failed.
    #[error("policy inference failed: {0}")]
    Inference(String),
}

/// Read only the contract from an ONNX file's metadata (no graph checks).
pub fn read_contract(path: &Path, bytes: &[u8]) -> Result<Contract, PolicyError> {
    let proto = tract_onnx::onnx()
        .proto_model_for_read(&mut &bytes[..])
        .map_err(|e| onnx_err(path, e))?;
    contract_of(path, &proto)
}

/// The contract in a parsed file's `metadata_props`.
fn contract_of(path: &Path, proto: &tract_onnx::pb::ModelProto) -> Result<Contract, PolicyError> {
    Contract::from_metadata(|key| {
        proto
            .metadata_props
            .iter()
            .find(|e| e.key == key)
            .map(|e| e.value.clone())
    })
    .map_err(|source| PolicyError::Metadata {
        path: path.to_path_buf(),
        source,
    })
}

type Plan = TypedSimplePlan;

/// How the policy is executed each cycle.
enum Executor {
    Native(Box<NativeGraph>),
    Tract,
}

/// A loaded, checked policy.
pub struct Policy {
    path: PathBuf,
    contract: Contract,
    plan: Arc<Plan>,
    exec: Executor,
}

impl std::fmt::Debug for Policy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Policy")
            .field("path", &self.path)
            .field("backend", &self.backend())
            .finish_non_exhaustive()
    }
}

fn onnx_err(path: &Path, e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Onnx {
        path: path.to_path_buf(),
        message: format!("{e:#}"),
    }
}

impl Policy {
    /// Load a policy and check it against the contract the robot expects.
    pub fn load(path: impl AsRef<Path>, expected: &Contract) -> Result<Policy, PolicyError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_bytes(path, &bytes, expected)
    }

    /// Load from bytes (`path` names it in messages).
    pub fn from_bytes(path: &Path, bytes: &[u8], expected: &Contract) -> Result<Policy, PolicyError> {
        let onnx = tract_onnx::onnx();
        // parse the protobuf
        let proto = onnx
            .proto_model_for_read(&mut &bytes[..])
            .map_err(|e| onnx_err(path, e))?;
        // build tract's inference model
        let model = onnx.model_for_proto_model(&proto).map_err(|e| onnx_err(path, e))?;
        let contract = contract_of(path, &proto)?;
        let differences = contract.differences(expected);
        if !differences.is_empty() {
            return Err(PolicyError::Mismatch {
                path: path.to_path_buf(),
                differences,
            });
        }
        let shape_err = |what: String| PolicyError::Shape {
            path: path.to_path_buf(),
            what,
        };
        if model.inputs.len() != 1 || model.outputs.len() != 1 {
            return Err(shape_err(format!(
                "has {} inputs and {} outputs, the contract needs 1 and 1",
                model.inputs.len(),
                model.outputs.len()
            )));
        }
        // The declared input must have OBS_SIZE features in its last dimension.
        let declared = model.input_fact(0).map_err(|e| onnx_err(path, e))?.clone();
        let last = declared
            .shape
            .dims()
            .last()
            .and_then(|d| d.concretize())
            .and_then(|d| d.to_i64().ok());
        if let Some(n) = last {
            if n as usize != OBS_SIZE {
                return Err(shape_err(format!(
                    "input has {n} features, the observation has {OBS_SIZE} ({})",
                    expected.obs_layout
                )));
            }
        }
        let typed = model
            // fix the input: one observation of OBS_SIZE f32
            .with_input_fact(0, f32::fact([1, OBS_SIZE]).into())
            .and_then(|m| m.into_optimized())
            .map_err(|e| shape_err(format!("cannot run with input [1, {OBS_SIZE}]: {e:#}")))?;
        let out = typed.output_fact(0).map_err(|e| onnx_err(path, e))?;
        let out_shape: Option<Vec<usize>> = out.shape.as_concrete().map(|s| s.to_vec());
        if out_shape.as_deref() != Some(&[1, ACTION_SIZE]) {
            return Err(shape_err(format!(
                "output shape is {:?}, the action needs [1, {ACTION_SIZE}]",
                out.shape
            )));
        }
        // make the model runnable
        let plan = typed.into_runnable().map_err(|e| onnx_err(path, e))?;
        let mut policy = Policy {
            path: path.to_path_buf(),
            contract,
            plan,
            exec: Executor::Tract,
        };
        if let Some(g) = proto.graph.as_ref().and_then(NativeGraph::compile) {
            policy.exec = Executor::Native(Box::new(g));
            let worst = policy.parity_with_tract(16)?;
            if worst > PARITY_TOLERANCE {
                return Err(PolicyError::Inference(format!(
                    "{}: the native evaluator differs from tract by {worst:e} (> {PARITY_TOLERANCE:e})",
                    path.display()
                )));
            }
        }
        Ok(policy)
    }

    /// The contract read from the file.
    pub fn contract(&self) -> &Contract {
        &self.contract
    }

    /// `"native"` (allocation-free) or `"tract"`.
    pub fn backend(&self) -> &'static str {
        match self.exec {
            Executor::Native(_) => "native",
            Executor::Tract => "tract",
        }
    }

    /// Whether [`Policy::infer`] runs without allocating.
    pub fn allocation_free(&self) -> bool {
        matches!(self.exec, Executor::Native(_))
    }

    /// Dense layer widths on the longest input-to-output path, when the policy runs on
    /// the native evaluator.
    pub fn widths(&self) -> Option<Vec<usize>> {
        match &self.exec {
            Executor::Native(g) => Some(g.widths().to_vec()),
            Executor::Tract => None,
        }
    }

    /// Run the policy: observation in, action (in [-1, 1] if the policy squashes) out.
    pub fn infer(&mut self, obs: &[f32; OBS_SIZE], action: &mut [f32; ACTION_SIZE]) -> Result<(), PolicyError> {
        match &mut self.exec {
            Executor::Native(g) => {
                g.run(obs, action);
                Ok(())
            }
            Executor::Tract => self.infer_tract(obs, action),
        }
    }

    /// Run on tract (allocates); the reference the native evaluator is checked against.
    pub fn infer_tract(&self, obs: &[f32; OBS_SIZE], action: &mut [f32; ACTION_SIZE]) -> Result<(), PolicyError> {
        let input = Tensor::from_shape(&[1, OBS_SIZE], obs).map_err(|e| PolicyError::Inference(e.to_string()))?;
        let out = self
            .plan
            .run(tvec!(input.into()))
            .map_err(|e| PolicyError::Inference(format!("{e:#}")))?;
        let view = out[0]
            .to_plain_array_view::<f32>()
            .map_err(|e| PolicyError::Inference(e.to_string()))?;
        for (a, v) in action.iter_mut().zip(view.iter()) {
            *a = *v;
        }
        Ok(())
    }

    /// Largest |native - tract| over `n` pseudo-random observations in [-2, 2].
    pub fn parity_with_tract(&mut self, n: usize) -> Result<f32, PolicyError> {
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut worst = 0.0f32;
        for _ in 0..n {
            let mut obs = [0.0f32; OBS_SIZE];
            for v in &mut obs {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                *v = (state >> 40) as f32 / (1u64 << 24) as f32 * 4.0 - 2.0;
            }
            let (mut a, mut b) = ([0.0; ACTION_SIZE], [0.0; ACTION_SIZE]);
            self.infer(&obs, &mut a)?;
            self.infer_tract(&obs, &mut b)?;
            for (x, y) in a.iter().zip(&b) {
                worst = worst.max((x - y).abs());
            }
        }
        Ok(worst)
    }
}
