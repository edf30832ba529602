//! The allocation-free policy evaluator: an ONNX graph compiled once, at load time, into
//! a list of operations over one preallocated `f32` arena.
//!
//! It covers what policy exporters write for one observation: dense layers (`Gemm`, or
//! `MatMul` by a weight), activations (`Relu`, `Tanh`, `Sigmoid`, and `Sqrt`), element-wise
//! arithmetic with broadcasting of scalars (`Add`, `Sub`, `Mul`, `Div`), `Clip`,
//! `Gather` of constant indices, `Concat`, the shape-only ops (`Identity`, `Unsqueeze`,
//! `Squeeze`, `Reshape`, `Flatten`, which alias their input), and constants (`Constant`,
//! initialisers, `ConstantOfShape` of a `Shape`). So a plain SB3/rlkit actor and the
//! residual policies of `policy-export` (an MLP plus a Fourier series of the phase) both
//! run here. Every shape is fixed by the `[1, OBS_SIZE]` input; every value that is not
//! pure shape has its own slice of the arena, placed after the slices it is computed
//! from, so a run is a walk over the operations with no allocation and no look-up.
//! Anything else (an unknown op, a value with more than one non-unit axis where the op
//! would need it, a broadcast that is not of a scalar) makes [`NativeGraph::compile`]
//! return `None`, and the policy runs on tract.
//!
//! NaN propagates through every op as in onnxruntime (`Relu(NaN)`, `Clip(NaN)`,
//! `Tanh(NaN)` are NaN): nothing upstream of the guard turns a NaN into a number.

use std::collections::HashMap;

use tract_onnx::pb;

use super::dense::{Kernel, PackedDense};
use crate::contract::{ACTION_SIZE, OBS_SIZE};

/// Largest dense layer width accepted (2 x 512 SAC actors are far below it).
pub const MAX_WIDTH: usize = 4096;
/// Largest arena, in floats (a 2 x 512 actor with a Fourier prior needs ~2,000).
const MAX_ARENA: usize = 1 << 20;

/// A value of the graph: where it lives in the arena and its static shape.
#[derive(Debug, Clone)]
struct Val {
    off: usize,
    shape: Vec<usize>,
}

impl Val {
    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Unary {
    Relu,
    Tanh,
    Sigmoid,
    Sqrt,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Binary {
    Add,
    Sub,
    Mul,
    Div,
}

/// One compiled operation; offsets and lengths index the arena.
#[derive(Debug, Clone)]
enum Op {
    /// `y = W x + b`, `W` packed at load time (see [`super::dense`]).
    Dense {
        x: usize,
        y: usize,
        d: PackedDense,
    },
    Unary {
        x: usize,
        y: usize,
        n: usize,
        f: Unary,
    },
    /// `a` and `b` have `n` values or 1 (a broadcast scalar), decided per run outside the
    /// loop over the values.
    Binary {
        a: (usize, usize),
        b: (usize, usize),
        y: usize,
        n: usize,
        f: Binary,
    },
    Clip {
        x: usize,
        y: usize,
        n: usize,
        lo: f32,
        hi: f32,
    },
    Gather {
        x: usize,
        y: usize,
        idx: Vec<usize>,
    },
    Concat {
        xs: Vec<(usize, usize)>,
        y: usize,
    },
}

/// A compiled policy graph: run it with [`NativeGraph::run`], no allocation per call.
#[derive(Debug, Clone)]
pub struct NativeGraph {
    ops: Vec<Op>,
    arena: Vec<f32>,
    out: usize,
    widths: Vec<usize>,
    kernel: Kernel,
}

/// Compile-time state: the values by name, integer constants, the arena being laid out.
struct Builder<'g> {
    graph: &'g pb::GraphProto,
    vals: HashMap<String, Val>,
    /// Float constants' data (also in the arena), for ops that need them at build time.
    consts: HashMap<String, Vec<f32>>,
    /// Integer tensors known at build time (indices, axes, shapes) with their shape.
    ints: HashMap<String, (Vec<i64>, Vec<usize>)>,
    /// For each value, the dense widths on its longest path from the input.
    chains: HashMap<String, Vec<usize>>,
    arena: Vec<f32>,
    ops: Vec<Op>,
}

fn floats(t: &pb::TensorProto) -> Option<Vec<f32>> {
    if t.data_type != 1 {
        return None;
    }
    if !t.float_data.is_empty() {
        Some(t.float_data.clone())
    } else if t.raw_data.len().is_multiple_of(4) {
        Some(
            t.raw_data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
        )
    } else {
        None
    }
}

fn ints(t: &pb::TensorProto) -> Option<Vec<i64>> {
    match t.data_type {
        7 if !t.int64_data.is_empty() => Some(t.int64_data.clone()),
        7 if t.raw_data.len().is_multiple_of(8) => Some(
            t.raw_data
                .chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
        ),
        6 if !t.int32_data.is_empty() => Some(t.int32_data.iter().map(|&v| v.into()).collect()),
        6 if t.raw_data.len().is_multiple_of(4) => Some(
            t.raw_data
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().expect("4 bytes")).into())
                .collect(),
        ),
        _ => None,
    }
}

fn dims(t: &pb::TensorProto) -> Option<Vec<usize>> {
    t.dims.iter().map(|&d| usize::try_from(d).ok()).collect()
}

/// An axis in `[-rank, rank)` as an index.
fn axis(a: i64, rank: usize) -> Option<usize> {
    let r = rank as i64;
    let a = if a < 0 { a + r } else { a };
    (0..r).contains(&a).then_some(a as usize)
}

fn attr<'n>(n: &'n pb::NodeProto, name: &str) -> Option<&'n pb::AttributeProto> {
    n.attribute.iter().find(|a| a.name == name)
}

impl<'g> Builder<'g> {
    fn new(graph: &'g pb::GraphProto) -> Self {
        Builder {
            graph,
            vals: HashMap::new(),
            consts: HashMap::new(),
            ints: HashMap::new(),
            chains: HashMap::new(),
            arena: Vec::new(),
            ops: Vec::new(),
        }
    }

    /// Reserve `len` floats of the arena.
    fn alloc(&mut self, len: usize) -> Option<usize> {
        let off = self.arena.len();
        if off + len > MAX_ARENA {
            return None;
        }
        self.arena.resize(off + len, 0.0);
        Some(off)
    }

    fn add_const(&mut self, name: &str, data: Vec<f32>, shape: Vec<usize>) -> Option<()> {
        if data.len() != shape.iter().product::<usize>() {
            return None;
        }
        let off = self.alloc(data.len())?;
        self.arena[off..off + data.len()].copy_from_slice(&data);
        self.vals.insert(name.to_string(), Val { off, shape });
        self.consts.insert(name.to_string(), data);
        Some(())
    }

    fn add_tensor(&mut self, name: &str, t: &pb::TensorProto) -> Option<()> {
        let shape = dims(t)?;
        if let Some(v) = ints(t) {
            self.ints.insert(name.to_string(), (v, shape));
            Some(())
        } else {
            self.add_const(name, floats(t)?, shape)
        }
    }

    /// The value `name`, loading it from the initialisers on first use.
    fn val(&mut self, name: &str) -> Option<Val> {
        if !self.vals.contains_key(name) {
            let t = self.graph.initializer.iter().find(|t| t.name == name)?;
            self.add_tensor(name, t)?;
        }
        self.vals.get(name).cloned()
    }

    fn int_input(&mut self, name: &str) -> Option<Vec<i64>> {
        if !self.ints.contains_key(name) {
            let t = self.graph.initializer.iter().find(|t| t.name == name)?;
            self.add_tensor(name, t)?;
        }
        self.ints.get(name).map(|(v, _)| v.clone())
    }

    fn const_input(&mut self, name: &str) -> Option<Vec<f32>> {
        self.val(name)?;
        self.consts.get(name).cloned()
    }

    fn chain(&self, inputs: &[&String]) -> Vec<usize> {
        inputs
            .iter()
            .filter_map(|n| self.chains.get(*n))
            .max_by_key(|c| c.len())
            .cloned()
            .unwrap_or_default()
    }

    /// A new value `name` of `shape` computed by an op (its own arena slice).
    fn output(&mut self, name: &str, shape: Vec<usize>, chain: Vec<usize>) -> Option<Val> {
        let off = self.alloc(shape.iter().product())?;
        let v = Val { off, shape };
        self.vals.insert(name.to_string(), v.clone());
        self.chains.insert(name.to_string(), chain);
        Some(v)
    }

    /// An output that is the input `from`'s data with another shape (no op, no copy). A
    /// constant stays a constant, so a `Gemm` can take an `Identity` of an initialiser as
    /// its bias (torch's exporter writes one where two layers' biases are equal).
    fn alias(&mut self, name: &str, from: &str, x: &Val, shape: Vec<usize>, chain: Vec<usize>) -> Option<()> {
        if shape.iter().product::<usize>() != x.len() {
            return None;
        }
        if let Some(data) = self.consts.get(from).cloned() {
            self.consts.insert(name.to_string(), data);
        }
        self.vals.insert(name.to_string(), Val { off: x.off, shape });
        self.chains.insert(name.to_string(), chain);
        Some(())
    }

    fn node(&mut self, n: &pb::NodeProto) -> Option<()> {
        let out = n.output.first()?.as_str();
        if n.output.len() != 1 {
            return None;
        }
        let chain = self.chain(&n.input.iter().collect::<Vec<_>>());
        let input = |k: usize| n.input.get(k).filter(|s| !s.is_empty()).cloned();
        match n.op_type.as_str() {
            "Constant" => {
                let t = attr(n, "value")?.t.as_ref()?;
                self.add_tensor(out, t)
            }
            "Shape" => {
                let x = self.val(&input(0)?)?;
                let shape: Vec<i64> = x.shape.iter().map(|&d| d as i64).collect();
                let rank = shape.len();
                self.ints.insert(out.to_string(), (shape, vec![rank]));
                Some(())
            }
            "ConstantOfShape" => {
                let shape: Vec<usize> = self
                    .int_input(&input(0)?)?
                    .iter()
                    .map(|&d| usize::try_from(d).ok())
                    .collect::<Option<_>>()?;
                let value = match attr(n, "value").and_then(|a| a.t.as_ref()) {
                    Some(t) => *floats(t)?.first()?,
                    None => 0.0,
                };
                let len = shape.iter().product();
                self.add_const(out, vec![value; len], shape)
            }
            "Identity" => {
                let src = input(0)?;
                if let Some(v) = self.int_input(&src) {
                    // An integer tensor (a shape, indices) known at build time stays one.
                    let dims = self.ints[&src].1.clone();
                    self.ints.insert(out.to_string(), (v, dims));
                    return Some(());
                }
                let x = self.val(&src)?;
                let s = x.shape.clone();
                self.alias(out, &src, &x, s, chain)
            }
            "Unsqueeze" => {
                let src = input(0)?;
                let x = self.val(&src)?;
                let axes = match input(1) {
                    Some(a) => self.int_input(&a)?,
                    None => attr(n, "axes")?.ints.clone(),
                };
                let rank = x.shape.len() + axes.len();
                let mut axes: Vec<usize> = axes.iter().map(|&a| axis(a, rank)).collect::<Option<_>>()?;
                axes.sort_unstable();
                let mut shape = x.shape.clone();
                for a in axes {
                    if a > shape.len() {
                        return None;
                    }
                    shape.insert(a, 1);
                }
                self.alias(out, &src, &x, shape, chain)
            }
            "Squeeze" => {
                let src = input(0)?;
                let x = self.val(&src)?;
                let axes = match input(1) {
                    Some(a) => Some(self.int_input(&a)?),
                    None => attr(n, "axes").map(|a| a.ints.clone()),
                };
                let shape = match axes {
                    None => x.shape.iter().copied().filter(|&d| d != 1).collect(),
                    Some(axes) => {
                        let axes: Vec<usize> = axes.iter().map(|&a| axis(a, x.shape.len())).collect::<Option<_>>()?;
                        if axes.iter().any(|&a| x.shape[a] != 1) {
                            return None;
                        }
                        (0..x.shape.len())
                            .filter(|a| !axes.contains(a))
                            .map(|a| x.shape[a])
                            .collect()
                    }
                };
                self.alias(out, &src, &x, shape, chain)
            }
            "Reshape" => {
                let src = input(0)?;
                let x = self.val(&src)?;
                let want = self.int_input(&input(1)?)?;
                let mut shape = Vec::with_capacity(want.len());
                let mut infer = None;
                for (k, &d) in want.iter().enumerate() {
                    match d {
                        0 => shape.push(*x.shape.get(k)?),
                        -1 if infer.is_none() => {
                            infer = Some(k);
                            shape.push(1);
                        }
                        d if d > 0 => shape.push(d as usize),
                        _ => return None,
                    }
                }
                if let Some(k) = infer {
                    let known: usize = shape.iter().product();
                    if known == 0 || !x.len().is_multiple_of(known) {
                        return None;
                    }
                    shape[k] = x.len() / known;
                }
                self.alias(out, &src, &x, shape, chain)
            }
            "Flatten" => {
                let src = input(0)?;
                let x = self.val(&src)?;
                let a = attr(n, "axis").map_or(1, |a| a.i);
                let a = if a == x.shape.len() as i64 {
                    x.shape.len()
                } else {
                    axis(a, x.shape.len())?
                };
                let shape = vec![x.shape[..a].iter().product(), x.shape[a..].iter().product()];
                self.alias(out, &src, &x, shape, chain)
            }
            "Relu" | "Tanh" | "Sigmoid" | "Sqrt" => {
                let src = input(0)?;
                let x = self.val(&src)?;
                let f = match n.op_type.as_str() {
                    "Relu" => Unary::Relu,
                    "Tanh" => Unary::Tanh,
                    "Sqrt" => Unary::Sqrt,
                    _ => Unary::Sigmoid,
                };
                let y = self.output(out, x.shape.clone(), chain)?;
                self.ops.push(Op::Unary {
                    x: x.off,
                    y: y.off,
                    n: x.len(),
                    f,
                });
                Some(())
            }
            "Add" | "Sub" | "Mul" | "Div" => {
                let (a, b) = (self.val(&input(0)?)?, self.val(&input(1)?)?);
                let f = match n.op_type.as_str() {
                    "Add" => Binary::Add,
                    "Sub" => Binary::Sub,
                    "Mul" => Binary::Mul,
                    _ => Binary::Div,
                };
                let shape = broadcast(&a.shape, &b.shape)?;
                let len: usize = shape.iter().product();
                // Flat indexing is right when each side is the whole output (same non-unit
                // axes, in order) or a single value.
                let squeeze = |s: &[usize]| s.iter().copied().filter(|&d| d != 1).collect::<Vec<_>>();
                for v in [&a, &b] {
                    if v.len() != 1 && (v.len() != len || squeeze(&v.shape) != squeeze(&shape)) {
                        return None;
                    }
                }
                let y = self.output(out, shape, chain)?;
                self.ops.push(Op::Binary {
                    a: (a.off, a.len()),
                    b: (b.off, b.len()),
                    y: y.off,
                    n: len,
                    f,
                });
                Some(())
            }
            "Clip" => {
                let x = self.val(&input(0)?)?;
                let (lo, hi) = if n.input.len() > 1 || (attr(n, "min").is_none() && attr(n, "max").is_none()) {
                    let bound = |b: &mut Self, k: usize, default: f32| -> Option<f32> {
                        match input(k) {
                            Some(name) => b.const_input(&name).filter(|v| v.len() == 1).map(|v| v[0]),
                            None => Some(default),
                        }
                    };
                    (bound(self, 1, f32::NEG_INFINITY)?, bound(self, 2, f32::INFINITY)?)
                } else {
                    (
                        attr(n, "min").map_or(f32::NEG_INFINITY, |a| a.f),
                        attr(n, "max").map_or(f32::INFINITY, |a| a.f),
                    )
                };
                let y = self.output(out, x.shape.clone(), chain)?;
                self.ops.push(Op::Clip {
                    x: x.off,
                    y: y.off,
                    n: x.len(),
                    lo,
                    hi,
                });
                Some(())
            }
            "Gather" => {
                let x = self.val(&input(0)?)?;
                let name = input(1)?;
                self.int_input(&name)?;
                let (idx, idx_shape) = self.ints.get(&name)?.clone();
                let a = axis(attr(n, "axis").map_or(0, |a| a.i), x.shape.len())?;
                // Only a gather along the one non-unit axis (or a unit one) is flat.
                if x.shape.iter().enumerate().any(|(k, &d)| k != a && d != 1) {
                    return None;
                }
                let len = x.shape[a] as i64;
                let idx: Vec<usize> = idx
                    .iter()
                    .map(|&i| {
                        let i = if i < 0 { i + len } else { i };
                        (0..len).contains(&i).then_some(i as usize)
                    })
                    .collect::<Option<_>>()?;
                let shape = [&x.shape[..a], &idx_shape[..], &x.shape[a + 1..]].concat();
                let y = self.output(out, shape, chain)?;
                self.ops.push(Op::Gather {
                    x: x.off,
                    y: y.off,
                    idx,
                });
                Some(())
            }
            "Concat" => {
                let xs: Vec<Val> = n.input.iter().map(|i| self.val(i)).collect::<Option<_>>()?;
                let first = xs.first()?;
                let a = axis(attr(n, "axis")?.i, first.shape.len())?;
                let mut shape = first.shape.clone();
                shape[a] = 0;
                for x in &xs {
                    if x.shape.len() != shape.len()
                        || (0..shape.len()).any(|k| k != a && x.shape[k] != shape[k])
                        || x.shape.iter().enumerate().any(|(k, &d)| k != a && d != 1)
                    {
                        return None;
                    }
                    shape[a] += x.shape[a];
                }
                let y = self.output(out, shape, chain)?;
                self.ops.push(Op::Concat {
                    xs: xs.iter().map(|x| (x.off, x.len())).collect(),
                    y: y.off,
                });
                Some(())
            }
            "Gemm" => {
                let x = self.val(&input(0)?)?;
                let w_name = input(1)?;
                let w = self.graph.initializer.iter().find(|t| t.name == w_name)?;
                let wd = dims(w)?;
                if attr(n, "transA").is_some_and(|a| a.i != 0) || wd.len() != 2 || x.shape.len() != 2 || x.shape[0] != 1
                {
                    return None;
                }
                let alpha = attr(n, "alpha").map_or(1.0, |a| a.f);
                let beta = attr(n, "beta").map_or(1.0, |a| a.f);
                let trans_b = attr(n, "transB").is_some_and(|a| a.i != 0);
                let (inputs, outputs) = if trans_b { (wd[1], wd[0]) } else { (wd[0], wd[1]) };
                if inputs != x.shape[1] || outputs > MAX_WIDTH {
                    return None;
                }
                let wm = dense_rows(&floats(w)?, inputs, outputs, trans_b, alpha);
                let b = match input(2) {
                    Some(c) => {
                        let bv = self.const_input(&c)?;
                        match bv.len() {
                            1 => vec![beta * bv[0]; outputs],
                            k if k == outputs => bv.iter().map(|v| beta * v).collect(),
                            _ => return None,
                        }
                    }
                    None => vec![0.0; outputs],
                };
                self.dense(out, &x, vec![1, outputs], wm, b, inputs, outputs, chain)
            }
            "MatMul" => {
                let x = self.val(&input(0)?)?;
                let w_name = input(1)?;
                let w = self.graph.initializer.iter().find(|t| t.name == w_name)?;
                let wd = dims(w)?;
                let inputs = *x.shape.last()?;
                if wd.len() != 2 || wd[0] != inputs || wd[1] > MAX_WIDTH || x.len() != inputs {
                    return None;
                }
                let outputs = wd[1];
                let wm = dense_rows(&floats(w)?, inputs, outputs, false, 1.0);
                let mut shape = x.shape.clone();
                *shape.last_mut()? = outputs;
                self.dense(out, &x, shape, wm, vec![0.0; outputs], inputs, outputs, chain)
            }
            _ => None,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn dense(
        &mut self,
        out: &str,
        x: &Val,
        shape: Vec<usize>,
        w: Vec<f32>,
        b: Vec<f32>,
        inputs: usize,
        outputs: usize,
        mut chain: Vec<usize>,
    ) -> Option<()> {
        if chain.is_empty() {
            chain.push(inputs);
        }
        chain.push(outputs);
        let d = PackedDense::new(&w, &b, inputs, outputs)?;
        let y = self.output(out, shape, chain)?;
        self.ops.push(Op::Dense { x: x.off, y: y.off, d });
        Some(())
    }
}

/// A weight initialiser as the row-major `outputs x inputs` matrix `Op::Dense` reads,
/// scaled by `alpha`: stored `inputs x outputs` (MatMul, Gemm) unless `transposed`
/// (Gemm's `transB`, torch's layout).
fn dense_rows(raw: &[f32], inputs: usize, outputs: usize, transposed: bool, alpha: f32) -> Vec<f32> {
    let mut w = vec![0.0; inputs * outputs];
    for o in 0..outputs {
        for i in 0..inputs {
            let v = if transposed {
                raw[o * inputs + i]
            } else {
                raw[i * outputs + o]
            };
            w[o * inputs + i] = alpha * v;
        }
    }
    w
}

/// Numpy broadcasting of two static shapes.
fn broadcast(a: &[usize], b: &[usize]) -> Option<Vec<usize>> {
    let rank = a.len().max(b.len());
    let dim = |s: &[usize], k: usize| if k + s.len() < rank { 1 } else { s[k + s.len() - rank] };
    (0..rank)
        .map(|k| match (dim(a, k), dim(b, k)) {
            (x, y) if x == y => Some(x),
            (1, y) => Some(y),
            (x, 1) => Some(x),
            _ => None,
        })
        .collect()
}

impl NativeGraph {
    /// Compile an ONNX graph with one `[batch, OBS_SIZE]` input and one `[batch,
    /// ACTION_SIZE]` output, for batch 1, to run on [`Kernel::best`]; `None` if any part of
    /// it is not covered.
    pub fn compile(graph: &pb::GraphProto) -> Option<NativeGraph> {
        Self::compile_with(graph, Kernel::best())
    }

    /// [`NativeGraph::compile`] for a given kernel (the tests force [`Kernel::PORTABLE`]).
    pub fn compile_with(graph: &pb::GraphProto, kernel: Kernel) -> Option<NativeGraph> {
        let mut b = Builder::new(graph);
        let initialised = |name: &str| graph.initializer.iter().any(|t| t.name == name);
        let mut inputs = graph.input.iter().filter(|i| !initialised(&i.name));
        let input = inputs.next()?;
        if inputs.next().is_some() || graph.output.len() != 1 {
            return None;
        }
        let off = b.alloc(OBS_SIZE)?;
        b.vals.insert(
            input.name.clone(),
            Val {
                off,
                shape: vec![1, OBS_SIZE],
            },
        );
        b.chains.insert(input.name.clone(), Vec::new());
        for node in &graph.node {
            b.node(node)?;
        }
        let name = &graph.output[0].name;
        let out = b.vals.get(name)?;
        if out.shape != [1, ACTION_SIZE] {
            return None;
        }
        Some(NativeGraph {
            ops: b.ops,
            out: out.off,
            widths: b.chains.get(name).cloned().unwrap_or_default(),
            arena: b.arena,
            kernel,
        })
    }

    /// The kernel the dense layers run on.
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Run the dense layers on `kernel` from now on (the weights' packing is the same).
    pub fn set_kernel(&mut self, kernel: Kernel) {
        self.kernel = kernel;
    }

    /// Dense widths on the longest path from input to output, e.g. `[103, 512, 512, 25]`.
    pub fn widths(&self) -> &[usize] {
        &self.widths
    }

    /// Bring the dense layers' weights into the CPU's caches (see [`PackedDense::prefetch`]).
    pub fn prefetch(&self) {
        for op in &self.ops {
            if let Op::Dense { d, .. } = op {
                d.prefetch();
            }
        }
    }

    /// Evaluate on one observation.
    pub fn run(&mut self, x: &[f32; OBS_SIZE], y: &mut [f32; ACTION_SIZE]) {
        self.arena[..OBS_SIZE].copy_from_slice(x);
        for op in &self.ops {
            // Every op writes a slice placed after all the slices it reads.
            let out_at = match op {
                Op::Dense { y, .. }
                | Op::Unary { y, .. }
                | Op::Binary { y, .. }
                | Op::Clip { y, .. }
                | Op::Gather { y, .. }
                | Op::Concat { y, .. } => *y,
            };
            let (src, dst) = self.arena.split_at_mut(out_at);
            match op {
                Op::Dense { x, d, .. } => d.run(self.kernel, &src[*x..], dst),
                Op::Unary { x, n, f, .. } => {
                    let (x, y) = (&src[*x..*x + *n], &mut dst[..*n]);
                    match f {
                        // `f32::max` returns the number when one side is NaN: Relu(NaN) would
                        // be 0 and hide the NaN from the guard. onnxruntime gives NaN.
                        Unary::Relu => y
                            .iter_mut()
                            .zip(x)
                            .for_each(|(o, v)| *o = if v.is_nan() { *v } else { v.max(0.0) }),
                        Unary::Tanh => y.iter_mut().zip(x).for_each(|(o, v)| *o = v.tanh()),
                        Unary::Sigmoid => y.iter_mut().zip(x).for_each(|(o, v)| *o = 1.0 / (1.0 + (-v).exp())),
                        // NaN below 0, as in onnxruntime.
                        Unary::Sqrt => y.iter_mut().zip(x).for_each(|(o, v)| *o = v.sqrt()),
                    }
                }
                Op::Binary { a, b, n, f, .. } => {
                    let (a, b, y) = (&src[a.0..a.0 + a.1], &src[b.0..b.0 + b.1], &mut dst[..*n]);
                    match f {
                        Binary::Add => binary(a, b, y, |u, v| u + v),
                        Binary::Sub => binary(a, b, y, |u, v| u - v),
                        Binary::Mul => binary(a, b, y, |u, v| u * v),
                        Binary::Div => binary(a, b, y, |u, v| u / v),
                    }
                }
                Op::Clip { x, n, lo, hi, .. } => {
                    for (o, v) in dst[..*n].iter_mut().zip(&src[*x..*x + *n]) {
                        // max then min, as ONNX Clip: NaN stays NaN for the guard to catch.
                        *o = if v.is_nan() { *v } else { v.max(*lo).min(*hi) };
                    }
                }
                Op::Gather { x, idx, .. } => {
                    for (o, &i) in dst.iter_mut().zip(idx) {
                        *o = src[x + i];
                    }
                }
                Op::Concat { xs, .. } => {
                    let mut k = 0;
                    for &(off, len) in xs {
                        dst[k..k + len].copy_from_slice(&src[off..off + len]);
                        k += len;
                    }
                }
            }
        }
        y.copy_from_slice(&self.arena[self.out..self.out + ACTION_SIZE]);
    }
}

/// `y = f(a, b)` element-wise, where `a` or `b` may be one value broadcast: the case is
/// chosen once, so each loop is a straight pass the compiler vectorises.
#[inline(always)]
fn binary(a: &[f32], b: &[f32], y: &mut [f32], f: impl Fn(f32, f32) -> f32) {
    match (a, b) {
        (&[u], &[v]) => y.fill(f(u, v)),
        (&[u], b) => y.iter_mut().zip(b).for_each(|(o, &v)| *o = f(u, v)),
        (a, &[v]) => y.iter_mut().zip(a).for_each(|(o, &u)| *o = f(u, v)),
        (a, b) => y.iter_mut().zip(a.iter().zip(b)).for_each(|(o, (&u, &v))| *o = f(u, v)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn broadcasting_follows_numpy() {
        assert_eq!(broadcast(&[1, 25], &[25]), Some(vec![1, 25]));
        assert_eq!(broadcast(&[1, 25], &[]), Some(vec![1, 25]));
        assert_eq!(broadcast(&[25, 1], &[1, 25]), Some(vec![25, 25]));
        assert_eq!(broadcast(&[3], &[4]), None);
    }

    fn tensor(name: &str, dims: &[i64], data: &[f32]) -> pb::TensorProto {
        pb::TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: 1,
            float_data: data.to_vec(),
            ..Default::default()
        }
    }

    fn int_tensor(name: &str, dims: &[i64], data: &[i64]) -> pb::TensorProto {
        pb::TensorProto {
            name: name.into(),
            dims: dims.to_vec(),
            data_type: 7,
            int64_data: data.to_vec(),
            ..Default::default()
        }
    }

    fn node(op: &str, inputs: &[&str], output: &str) -> pb::NodeProto {
        pb::NodeProto {
            op_type: op.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            ..Default::default()
        }
    }

    /// `node` with one integer attribute.
    fn node_with(op: &str, inputs: &[&str], output: &str, attr: &str, i: i64) -> pb::NodeProto {
        let mut n = node(op, inputs, output);
        n.attribute.push(pb::AttributeProto {
            name: attr.into(),
            i,
            ..Default::default()
        });
        n
    }

    fn value(name: &str) -> pb::ValueInfoProto {
        pb::ValueInfoProto {
            name: name.into(),
            ..Default::default()
        }
    }

    /// `y = reshape(sigmoid(flatten(x) W + b) / 2 - x[0], [1, -1])`, against the same sum
    /// written out: the ops the real policy files do not use.
    #[test]
    fn matmul_add_sigmoid_div_sub_reshape_compute_what_they_say() {
        let w: Vec<f32> = (0..OBS_SIZE * ACTION_SIZE)
            .map(|k| ((k % 7) as f32 - 3.0) * 0.01)
            .collect();
        let b: Vec<f32> = (0..ACTION_SIZE).map(|k| k as f32 * 0.1).collect();
        let gather = node_with("Gather", &["obs", "idx"], "x0", "axis", 1);
        let graph = pb::GraphProto {
            input: vec![value("obs")],
            output: vec![value("y")],
            initializer: vec![
                tensor("W", &[OBS_SIZE as i64, ACTION_SIZE as i64], &w),
                tensor("b", &[ACTION_SIZE as i64], &b),
                tensor("two", &[], &[2.0]),
                int_tensor("shape", &[2], &[1, -1]),
                int_tensor("idx", &[], &[0]),
            ],
            node: vec![
                node("Flatten", &["obs"], "f"),
                node("MatMul", &["f", "W"], "m"),
                node("Add", &["m", "b"], "z"),
                node("Sigmoid", &["z"], "s"),
                node("Div", &["s", "two"], "h"),
                gather,
                node("Sub", &["h", "x0"], "d"),
                node("Reshape", &["d", "shape"], "y"),
            ],
            ..Default::default()
        };
        let mut g = NativeGraph::compile(&graph).expect("every op is covered");
        assert_eq!(g.widths(), [OBS_SIZE, ACTION_SIZE]);
        let x: [f32; OBS_SIZE] = std::array::from_fn(|k| (k as f32 * 0.37).sin());
        let mut y = [0.0; ACTION_SIZE];
        g.run(&x, &mut y);
        for (o, got) in y.iter().enumerate() {
            let z: f32 = b[o] + (0..OBS_SIZE).map(|i| x[i] * w[i * ACTION_SIZE + o]).sum::<f32>();
            let want = 1.0 / (1.0 + (-z).exp()) / 2.0 - x[0];
            assert!((got - want).abs() < 1e-5, "output {o}: {got} vs {want}");
        }
        // A broadcast that is not of a scalar, or an op it does not know: not compiled.
        let mut bad = graph.clone();
        bad.node[4] = node("Div", &["s", "W"], "h");
        assert!(NativeGraph::compile(&bad).is_none());
        let mut bad = graph;
        bad.node[3].op_type = "LeakyRelu".into();
        assert!(NativeGraph::compile(&bad).is_none());
    }

    /// torch's exporter folds equal initialisers into one and writes an `Identity` for the
    /// other name (an rlkit actor's zero biases): the `Gemm` must still see a constant
    /// bias, and an `Identity` of an integer shape must still be a shape.
    #[test]
    fn an_identity_of_an_initialiser_is_still_a_constant() {
        let h = 8;
        let w1: Vec<f32> = (0..h * OBS_SIZE).map(|k| ((k % 5) as f32 - 2.0) * 0.02).collect();
        let w2: Vec<f32> = (0..ACTION_SIZE * h).map(|k| ((k % 3) as f32 - 1.0) * 0.1).collect();
        let gemm = |inputs: &[&str], out: &str| node_with("Gemm", inputs, out, "transB", 1);
        let graph = pb::GraphProto {
            input: vec![value("obs")],
            output: vec![value("y")],
            initializer: vec![
                tensor("w1", &[h as i64, OBS_SIZE as i64], &w1),
                tensor("b1", &[h as i64], &[0.25; 8]),
                tensor("w2", &[ACTION_SIZE as i64, h as i64], &w2),
                tensor("b", &[ACTION_SIZE as i64], &[0.25; ACTION_SIZE]),
                int_tensor("shape", &[2], &[1, -1]),
            ],
            node: vec![
                node("Identity", &["b"], "b2"),
                node("Identity", &["shape"], "shape2"),
                gemm(&["obs", "w1", "b1"], "z1"),
                node("Relu", &["z1"], "r1"),
                gemm(&["r1", "w2", "b2"], "z2"),
                node("Tanh", &["z2"], "t"),
                node("Reshape", &["t", "shape2"], "y"),
            ],
            ..Default::default()
        };
        let mut g = NativeGraph::compile(&graph).expect("an Identity of an initialiser compiles");
        assert_eq!(g.widths(), [OBS_SIZE, h, ACTION_SIZE]);
        let x: [f32; OBS_SIZE] = std::array::from_fn(|k| (k as f32 * 0.11).cos());
        let mut y = [0.0; ACTION_SIZE];
        g.run(&x, &mut y);
        let r1: Vec<f32> = (0..h)
            .map(|j| (0.25 + (0..OBS_SIZE).map(|i| w1[j * OBS_SIZE + i] * x[i]).sum::<f32>()).max(0.0))
            .collect();
        for (o, got) in y.iter().enumerate() {
            let want = (0.25 + (0..h).map(|j| w2[o * h + j] * r1[j]).sum::<f32>()).tanh();
            assert!((got - want).abs() < 1e-5, "output {o}: {got} vs {want}");
        }
    }

    #[test]
    fn axes_wrap_and_are_bounded() {
        assert_eq!(axis(-1, 2), Some(1));
        assert_eq!(axis(1, 2), Some(1));
        assert_eq!(axis(2, 2), None);
        assert_eq!(axis(-3, 2), None);
    }

    /// Regression (issue 14, defect 2): `Relu` was `max(v, 0)`, which turns NaN into 0, so
    /// a NaN observation reached the guard as a number.
    #[test]
    fn nan_propagates_through_every_op_as_in_onnxruntime() {
        let graph = |op: &str| pb::GraphProto {
            input: vec![value("obs")],
            output: vec![value("y")],
            initializer: vec![int_tensor(
                "idx",
                &[ACTION_SIZE as i64],
                &(0..ACTION_SIZE as i64).collect::<Vec<_>>(),
            )],
            node: vec![
                node_with("Gather", &["obs", "idx"], "g", "axis", 1),
                node(op, &["g"], "y"),
            ],
            ..Default::default()
        };
        for op in ["Relu", "Tanh", "Sigmoid", "Sqrt"] {
            let mut g = NativeGraph::compile(&graph(op)).expect(op);
            let mut x = [0.5f32; OBS_SIZE];
            x[3] = f32::NAN;
            x[4] = -1.0;
            let mut y = [0.0; ACTION_SIZE];
            g.run(&x, &mut y);
            assert!(y[3].is_nan(), "{op}(NaN) = {}", y[3]);
            assert!(y[0].is_finite(), "{op}");
            if op == "Sqrt" {
                assert_eq!(y[0], 0.5f32.sqrt());
                assert!(y[4].is_nan(), "Sqrt(-1) is NaN, as in onnxruntime");
            } else {
                assert!(y[4].is_finite(), "{op}");
            }
        }
    }
}
