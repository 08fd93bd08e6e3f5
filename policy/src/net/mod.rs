//! Embedded inference of the guidance networks: no ONNX runtime, no framework in the hot path.
//!
//! A [`Manifest`] (JSON) names the architecture and a safetensors weights file. [`load`] checks
//! everything (version, every tensor's presence, dtype, shape and finiteness), folds batch norm
//! into the preceding convolution, and allocates every buffer once. [`SarActor::forward`] and
//! [`Mlp::forward`] then run without allocating, deterministically, in f32.
//!
//! Tensor names (PyTorch-style): `{branch}.block{b}.conv{i}.{weight,bias}` with optional
//! `.bn.{weight,bias,running_mean,running_var}`, `{branch}.fc{j}.{weight,bias}` for branches
//! `depth`, `lidar`, `state`, then `fusion.fc{j}` and `head`; an MLP has `mlp.fc{j}` and `head`.

// The batched training passes (feature `training`): the vehicle flies `load`'s networks only.
#[cfg(feature = "training")]
pub mod batch;
pub mod init;
pub mod kernels;
pub mod manifest;

use crate::obs::{Observation, DEPTH_H, DEPTH_W, MLP37_LEN, OBS_VERSION, SCAN_SECTORS, STATE_LEN};
use crate::{Action, Guidance};
pub use manifest::{Architecture, Manifest, MANIFEST_VERSION};
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};

/// Why a policy could not be loaded.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    /// A file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The manifest is not valid JSON or has wrong fields; the message names them.
    #[error("manifest {path}: {reason}")]
    Manifest {
        /// Path.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// The manifest's format version is not one this code reads.
    #[error("manifest version {found} is not supported (expected {MANIFEST_VERSION})")]
    Version {
        /// Version found.
        found: u32,
    },
    /// The weights file is not valid safetensors.
    #[error("weights file: {0}")]
    Weights(String),
    /// A tensor the architecture needs is missing.
    #[error("weights: missing tensor `{0}`")]
    MissingTensor(String),
    /// A tensor has the wrong shape.
    #[error("weights: tensor `{name}` has shape {found:?}, expected {expected:?}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Shape the architecture needs.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// A tensor is not f32.
    #[error("weights: tensor `{0}` is not F32")]
    DType(String),
    /// A tensor holds NaN or infinity.
    #[error("weights: tensor `{0}` holds a NaN or an infinity")]
    NonFinite(String),
    /// The architecture is inconsistent (e.g. an image pooled to nothing).
    #[error("architecture: {0}")]
    Architecture(String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Act {
    Tanh,
    Leaky(f32),
}

#[derive(Debug, Clone)]
struct Dense {
    w: Vec<f32>,
    b: Vec<f32>,
    n_in: usize,
    act: Option<Act>,
}

impl Dense {
    fn run(&self, x: &[f32], out: &mut [f32]) {
        let out = &mut out[..self.b.len()];
        kernels::linear(&self.w, &self.b, &x[..self.n_in], out);
        match self.act {
            Some(Act::Tanh) => kernels::tanh(out),
            Some(Act::Leaky(s)) => kernels::leaky_relu(out, s),
            None => {}
        }
    }
}

#[derive(Debug, Clone)]
struct Conv {
    w: Vec<f32>,
    b: Vec<f32>,
    c_in: usize,
}

/// Weights by name, checked as they are taken.
pub(crate) struct Tensors<'a> {
    pub(crate) st: SafeTensors<'a>,
}

impl Tensors<'_> {
    pub(crate) fn get(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>, LoadError> {
        let t = self
            .st
            .tensor(name)
            .map_err(|_| LoadError::MissingTensor(name.to_string()))?;
        if t.dtype() != Dtype::F32 {
            return Err(LoadError::DType(name.to_string()));
        }
        if t.shape() != shape {
            return Err(LoadError::Shape {
                name: name.to_string(),
                expected: shape.to_vec(),
                found: t.shape().to_vec(),
            });
        }
        let v: Vec<f32> = t
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        if v.iter().any(|x| !x.is_finite()) {
            return Err(LoadError::NonFinite(name.to_string()));
        }
        Ok(v)
    }

    fn dense(
        &self,
        prefix: &str,
        n_in: usize,
        n_out: usize,
        act: Option<Act>,
    ) -> Result<Dense, LoadError> {
        Ok(Dense {
            w: self.get(&format!("{prefix}.weight"), &[n_out, n_in])?,
            b: self.get(&format!("{prefix}.bias"), &[n_out])?,
            n_in,
            act,
        })
    }

    /// A convolution with its batch norm folded in: `W' = W s`, `b' = (b - mean) s + beta`,
    /// `s = gamma / sqrt(var + eps)`.
    fn conv(
        &self,
        prefix: &str,
        c_in: usize,
        c_out: usize,
        kshape: &[usize],
        bn: Option<f32>,
    ) -> Result<Conv, LoadError> {
        let mut shape = vec![c_out, c_in];
        shape.extend_from_slice(kshape);
        let mut w = self.get(&format!("{prefix}.weight"), &shape)?;
        let mut b = self.get(&format!("{prefix}.bias"), &[c_out])?;
        if let Some(eps) = bn {
            let g = self.get(&format!("{prefix}.bn.weight"), &[c_out])?;
            let beta = self.get(&format!("{prefix}.bn.bias"), &[c_out])?;
            let mean = self.get(&format!("{prefix}.bn.running_mean"), &[c_out])?;
            let var = self.get(&format!("{prefix}.bn.running_var"), &[c_out])?;
            let per_out = w.len() / c_out;
            for oc in 0..c_out {
                if var[oc] + eps <= 0.0 {
                    return Err(LoadError::NonFinite(format!("{prefix}.bn.running_var")));
                }
                let s = g[oc] / (var[oc] + eps).sqrt();
                for v in &mut w[oc * per_out..(oc + 1) * per_out] {
                    *v *= s;
                }
                b[oc] = (b[oc] - mean[oc]) * s + beta[oc];
            }
        }
        Ok(Conv { w, b, c_in })
    }
}

#[derive(Debug, Clone)]
struct Branch2d {
    blocks: Vec<Vec<Conv>>,
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    fc: Vec<Dense>,
}

#[derive(Debug, Clone)]
struct Branch1d {
    blocks: Vec<Vec<Conv>>,
    c: usize,
    n: usize,
    k: usize,
    fc: Vec<Dense>,
}

/// The SAR paper's actor, loaded and ready to run.
#[derive(Debug, Clone)]
pub struct SarActor {
    depth: Branch2d,
    lidar: Branch1d,
    state: Vec<Dense>,
    fusion: Vec<Dense>,
    head: Dense,
    /// The discrete action set whose scores the head gives (empty: the head is the action).
    actions: Vec<[f32; 3]>,
    /// The head's outputs.
    scores: Vec<f32>,
    slope: f32,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    concat: Vec<f32>,
    /// Input lengths: depth, lidar, state.
    input_lens: [usize; 3],
}

/// The MLP variant, loaded and ready to run.
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Dense>,
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    input: usize,
    output: usize,
}

fn check_odd(k: usize, what: &str) -> Result<(), LoadError> {
    if k == 0 || k.is_multiple_of(2) {
        return Err(LoadError::Architecture(format!(
            "{what} kernel {k} must be odd"
        )));
    }
    Ok(())
}

fn dense_chain(
    t: &Tensors,
    prefix: &str,
    mut n_in: usize,
    widths: &[usize],
    act: Act,
    max: &mut usize,
) -> Result<(Vec<Dense>, usize), LoadError> {
    let mut v = Vec::with_capacity(widths.len());
    for (j, &n_out) in widths.iter().enumerate() {
        v.push(t.dense(&format!("{prefix}.fc{j}"), n_in, n_out, Some(act))?);
        *max = (*max).max(n_out);
        n_in = n_out;
    }
    Ok((v, n_in))
}

/// The most entries a discrete action set may have.
pub const MAX_DISCRETE_ACTIONS: usize = 1024;

impl SarActor {
    fn build(
        arch: &Architecture,
        t: &Tensors,
        actions: Option<&[[f32; 3]]>,
    ) -> Result<Self, LoadError> {
        let Architecture::SarActor {
            leaky_relu_slope,
            batch_norm,
            bn_eps,
            depth,
            lidar,
            state,
            fusion,
        } = arch
        else {
            return Err(LoadError::Architecture("not a sar_actor".into()));
        };
        let bn = batch_norm.then_some(*bn_eps);
        let mut max = 0usize;
        // Depth branch.
        check_odd(depth.kernel, "depth")?;
        let (mut c, mut h, mut w) = (depth.channels, depth.height, depth.width);
        max = max.max(c * h * w);
        let mut blocks = Vec::new();
        for (bi, block) in depth.blocks.iter().enumerate() {
            let mut convs = Vec::new();
            for (ci, &c_out) in block.iter().enumerate() {
                convs.push(t.conv(
                    &format!("depth.block{bi}.conv{ci}"),
                    c,
                    c_out,
                    &[depth.kernel, depth.kernel],
                    bn,
                )?);
                c = c_out;
                max = max.max(c * h * w);
            }
            blocks.push(convs);
            h /= 2;
            w /= 2;
            if h == 0 || w == 0 {
                return Err(LoadError::Architecture(format!(
                    "depth image pooled to nothing after block {bi}"
                )));
            }
        }
        let (dfc, d_emb) = dense_chain(t, "depth", c * h * w, &depth.fc, Act::Tanh, &mut max)?;
        let depth_b = Branch2d {
            blocks,
            c: depth.channels,
            h: depth.height,
            w: depth.width,
            k: depth.kernel,
            fc: dfc,
        };
        // LiDAR branch.
        check_odd(lidar.kernel, "lidar")?;
        let (mut c, mut n) = (lidar.channels, lidar.length);
        max = max.max(c * n);
        let mut blocks = Vec::new();
        for (bi, block) in lidar.blocks.iter().enumerate() {
            let mut convs = Vec::new();
            for (ci, &c_out) in block.iter().enumerate() {
                convs.push(t.conv(
                    &format!("lidar.block{bi}.conv{ci}"),
                    c,
                    c_out,
                    &[lidar.kernel],
                    bn,
                )?);
                c = c_out;
                max = max.max(c * n);
            }
            blocks.push(convs);
            n /= 2;
            if n == 0 {
                return Err(LoadError::Architecture(format!(
                    "lidar signal pooled to nothing after block {bi}"
                )));
            }
        }
        let (lfc, l_emb) = dense_chain(t, "lidar", c * n, &lidar.fc, Act::Tanh, &mut max)?;
        let lidar_b = Branch1d {
            blocks,
            c: lidar.channels,
            n: lidar.length,
            k: lidar.kernel,
            fc: lfc,
        };
        // State branch, fusion, head.
        let (sfc, s_emb) = dense_chain(t, "state", state.size, &state.fc, Act::Tanh, &mut max)?;
        let concat_len = d_emb + l_emb + s_emb;
        let (fus, f_out) = dense_chain(
            t,
            "fusion",
            concat_len,
            fusion,
            Act::Leaky(*leaky_relu_slope),
            &mut max,
        )?;
        let head = match actions {
            Some(a) => t.dense("head", f_out, a.len(), None)?,
            None => t.dense("head", f_out, 3, Some(Act::Tanh))?,
        };
        let actions = actions.map_or_else(Vec::new, <[_]>::to_vec);
        Ok(Self {
            depth: depth_b,
            lidar: lidar_b,
            state: sfc,
            fusion: fus,
            scores: vec![0.0; actions.len().max(3)],
            actions,
            head,
            slope: *leaky_relu_slope,
            buf_a: vec![0.0; max.max(concat_len)],
            buf_b: vec![0.0; max.max(concat_len)],
            concat: vec![0.0; concat_len],
            input_lens: [
                depth.channels * depth.height * depth.width,
                lidar.channels * lidar.length,
                state.size,
            ],
        })
    }

    /// Input lengths: depth (CHW), lidar (CL), state.
    pub fn input_lens(&self) -> [usize; 3] {
        self.input_lens
    }

    /// Depth input (channels, height, width).
    pub fn depth_shape(&self) -> (usize, usize, usize) {
        (self.depth.c, self.depth.h, self.depth.w)
    }

    /// Runs the network; inputs must have the lengths of [`SarActor::input_lens`] (shorter
    /// inputs are zero-padded, longer ones cut). Never allocates.
    pub fn forward(&mut self, depth: &[f32], lidar: &[f32], state: &[f32]) -> [f32; 3] {
        let Self {
            depth: db,
            lidar: lb,
            state: sb,
            fusion,
            head,
            actions,
            scores,
            slope,
            buf_a,
            buf_b,
            concat,
            input_lens,
        } = self;
        let mut off = 0;
        // Depth.
        let n0 = input_lens[0];
        copy_padded(depth, &mut buf_a[..n0]);
        let (mut c, mut h, mut w) = (db.c, db.h, db.w);
        for block in &db.blocks {
            for conv in block {
                let c_out = conv.b.len();
                kernels::conv2d_same(
                    &conv.w,
                    &conv.b,
                    &buf_a[..c * h * w],
                    conv.c_in,
                    h,
                    w,
                    db.k,
                    &mut buf_b[..c_out * h * w],
                );
                kernels::leaky_relu(&mut buf_b[..c_out * h * w], *slope);
                std::mem::swap(buf_a, buf_b);
                c = c_out;
            }
            kernels::maxpool2d(
                &buf_a[..c * h * w],
                c,
                h,
                w,
                &mut buf_b[..c * (h / 2) * (w / 2)],
            );
            std::mem::swap(buf_a, buf_b);
            h /= 2;
            w /= 2;
        }
        off += run_dense(&db.fc, buf_a, buf_b, &mut concat[off..]);
        // LiDAR.
        let n1 = input_lens[1];
        copy_padded(lidar, &mut buf_a[..n1]);
        let (mut c, mut n) = (lb.c, lb.n);
        for block in &lb.blocks {
            for conv in block {
                let c_out = conv.b.len();
                kernels::conv1d_same(
                    &conv.w,
                    &conv.b,
                    &buf_a[..c * n],
                    conv.c_in,
                    n,
                    lb.k,
                    &mut buf_b[..c_out * n],
                );
                kernels::leaky_relu(&mut buf_b[..c_out * n], *slope);
                std::mem::swap(buf_a, buf_b);
                c = c_out;
            }
            kernels::maxpool1d(&buf_a[..c * n], c, n, &mut buf_b[..c * (n / 2)]);
            std::mem::swap(buf_a, buf_b);
            n /= 2;
        }
        off += run_dense(&lb.fc, buf_a, buf_b, &mut concat[off..]);
        // State.
        let n2 = input_lens[2];
        copy_padded(state, &mut buf_a[..n2]);
        run_dense(sb, buf_a, buf_b, &mut concat[off..]);
        // Fusion and head.
        buf_a[..concat.len()].copy_from_slice(concat);
        for d in fusion.iter() {
            d.run(buf_a, buf_b);
            std::mem::swap(buf_a, buf_b);
        }
        if actions.is_empty() {
            let mut out = [0.0f32; 3];
            head.run(buf_a, &mut out);
            return out;
        }
        head.run(buf_a, scores);
        // The first of equal scores wins, so a decision repeats exactly.
        let mut best = 0;
        for (i, s) in scores.iter().enumerate() {
            if *s > scores[best] {
                best = i;
            }
        }
        actions[best]
    }

    /// The discrete action set (empty for a continuous actor).
    pub fn discrete_actions(&self) -> &[[f32; 3]] {
        &self.actions
    }
}

fn copy_padded(src: &[f32], dst: &mut [f32]) {
    let n = src.len().min(dst.len());
    dst[..n].copy_from_slice(&src[..n]);
    dst[n..].fill(0.0);
}

/// Runs a dense chain starting from `a`, writes the result into `out`; returns its length.
fn run_dense(layers: &[Dense], a: &mut Vec<f32>, b: &mut Vec<f32>, out: &mut [f32]) -> usize {
    for d in layers {
        d.run(a, b);
        std::mem::swap(a, b);
    }
    let n = layers.last().map_or(0, |d| d.b.len());
    out[..n].copy_from_slice(&a[..n]);
    n
}

impl Mlp {
    fn build(arch: &Architecture, t: &Tensors) -> Result<Self, LoadError> {
        let Architecture::Mlp {
            input,
            hidden,
            output,
        } = arch
        else {
            return Err(LoadError::Architecture("not an mlp".into()));
        };
        let mut max = *input.max(output);
        let (mut layers, last) = dense_chain(t, "mlp", *input, hidden, Act::Tanh, &mut max)?;
        layers.push(t.dense("head", last, *output, Some(Act::Tanh))?);
        Ok(Self {
            layers,
            buf_a: vec![0.0; max],
            buf_b: vec![0.0; max],
            input: *input,
            output: *output,
        })
    }

    /// Runs the MLP; writes `output` values into `out`. Never allocates.
    pub fn forward(&mut self, x: &[f32], out: &mut [f32]) {
        copy_padded(x, &mut self.buf_a[..self.input]);
        for d in &self.layers {
            d.run(&self.buf_a, &mut self.buf_b);
            std::mem::swap(&mut self.buf_a, &mut self.buf_b);
        }
        let n = self.output.min(out.len());
        out[..n].copy_from_slice(&self.buf_a[..n]);
    }

    /// Input and output lengths.
    pub fn dims(&self) -> (usize, usize) {
        (self.input, self.output)
    }
}

/// A loaded network of either kind.
#[derive(Debug, Clone)]
pub enum Network {
    /// The three-branch actor.
    SarActor(Box<SarActor>),
    /// The MLP.
    Mlp(Mlp),
    /// A fuzzy rule base.
    Fuzzy(Box<crate::fuzzy::FuzzyRuleBase>),
}

/// A manifest and its network.
#[derive(Debug, Clone)]
pub struct LoadedPolicy {
    /// The manifest as read.
    pub manifest: Manifest,
    /// The network, batch norm folded.
    pub network: Network,
    /// Bytes held by the weights and buffers.
    pub memory_bytes: usize,
}

pub(crate) fn manifest_err(path: &Path, reason: impl Into<String>) -> LoadError {
    LoadError::Manifest {
        path: path.display().to_string(),
        reason: reason.into(),
    }
}

/// Builds a network from a manifest and safetensors bytes.
///
/// # Errors
/// [`LoadError`] for any inconsistency between the manifest and the tensors.
pub fn from_parts(
    manifest: Manifest,
    weights: &[u8],
    path: &Path,
) -> Result<LoadedPolicy, LoadError> {
    if manifest.format != "sar-policy" {
        return Err(manifest_err(
            path,
            format!("format `{}` is not \"sar-policy\"", manifest.format),
        ));
    }
    if manifest.version != MANIFEST_VERSION {
        return Err(LoadError::Version {
            found: manifest.version,
        });
    }
    let n = &manifest.normalisation;
    if let Architecture::SarActor { state, .. } = &manifest.architecture {
        if n.state_mean.len() != state.size || n.state_std.len() != state.size {
            return Err(manifest_err(
                path,
                "normalisation.state_mean/state_std must have architecture.state.size entries",
            ));
        }
    }
    if n.state_std.iter().any(|s| !(s.is_finite() && *s > 0.0))
        || n.state_mean.iter().any(|m| !m.is_finite())
        || !n.depth_scale.is_finite()
        || !n.lidar_scale.is_finite()
    {
        return Err(manifest_err(
            path,
            "normalisation values must be finite, state_std > 0",
        ));
    }
    if manifest
        .decision_hz
        .is_some_and(|hz| !(hz.is_finite() && hz > 0.0 && hz <= 1000.0))
    {
        return Err(manifest_err(
            path,
            "decision_hz must be a rate in (0, 1000] decisions per second",
        ));
    }
    if let Some(a) = &manifest.discrete_actions {
        if a.is_empty() || a.len() > MAX_DISCRETE_ACTIONS {
            return Err(manifest_err(
                path,
                format!("discrete_actions must have 1 to {MAX_DISCRETE_ACTIONS} entries"),
            ));
        }
        if a.iter()
            .flatten()
            .any(|v| !(v.is_finite() && v.abs() <= 1.0))
        {
            return Err(manifest_err(
                path,
                "discrete_actions entries must be in [-1, 1] (units of action_scale)",
            ));
        }
        if matches!(manifest.architecture, Architecture::Mlp { .. }) {
            return Err(manifest_err(
                path,
                "discrete_actions need a sar_actor network",
            ));
        }
    }
    if let Architecture::FuzzyRules {
        features_version,
        rules,
    } = &manifest.architecture
    {
        if *features_version != crate::fuzzy::FEATURES_VERSION || *rules != crate::fuzzy::RULES {
            return Err(LoadError::Architecture(format!(
                "fuzzy rules v{features_version} x {rules}; this build has v{} x {}",
                crate::fuzzy::FEATURES_VERSION,
                crate::fuzzy::RULES
            )));
        }
        if manifest.discrete_actions.is_none() {
            return Err(manifest_err(
                path,
                "a fuzzy rule base needs discrete_actions",
            ));
        }
    }
    let st = SafeTensors::deserialize(weights).map_err(|e| LoadError::Weights(e.to_string()))?;
    let t = Tensors { st };
    let network = match &manifest.architecture {
        a @ Architecture::SarActor { .. } => Network::SarActor(Box::new(SarActor::build(
            a,
            &t,
            manifest.discrete_actions.as_deref(),
        )?)),
        a @ Architecture::Mlp { .. } => Network::Mlp(Mlp::build(a, &t)?),
        Architecture::FuzzyRules { rules, .. } => {
            let actions = manifest.discrete_actions.clone().unwrap_or_default();
            let theta = t.get("theta", &[*rules, actions.len()])?;
            Network::Fuzzy(Box::new(
                crate::fuzzy::FuzzyRuleBase::new(theta, actions)
                    .map_err(LoadError::Architecture)?,
            ))
        }
    };
    let memory_bytes = match &network {
        Network::SarActor(n) => {
            let mut v = (n.buf_a.len() + n.buf_b.len() + n.concat.len()) * 4;
            let dense = |d: &Dense| (d.w.len() + d.b.len()) * 4;
            for b in n.depth.blocks.iter().chain(&n.lidar.blocks) {
                v += b.iter().map(|c| (c.w.len() + c.b.len()) * 4).sum::<usize>();
            }
            v += n
                .depth
                .fc
                .iter()
                .chain(&n.lidar.fc)
                .chain(&n.state)
                .chain(&n.fusion)
                .map(dense)
                .sum::<usize>();
            v + dense(&n.head) + n.scores.len() * 4 + n.actions.len() * 12
        }
        Network::Fuzzy(f) => f.memory_bytes(),
        Network::Mlp(m) => {
            (m.buf_a.len() + m.buf_b.len()) * 4
                + m.layers
                    .iter()
                    .map(|d| (d.w.len() + d.b.len()) * 4)
                    .sum::<usize>()
        }
    };
    Ok(LoadedPolicy {
        manifest,
        network,
        memory_bytes,
    })
}

/// Loads a manifest and the weights it names.
///
/// # Errors
/// [`LoadError`] naming the file, field or tensor at fault.
pub fn load(manifest_path: &Path) -> Result<LoadedPolicy, LoadError> {
    let (manifest, bytes) = read_manifest(manifest_path, |m: &Manifest| &m.weights)?;
    from_parts(manifest, &bytes, manifest_path)
}

/// Reads a JSON manifest and the weights file it names (`weights`, relative to the manifest).
pub(crate) fn read_manifest<M: serde::de::DeserializeOwned>(
    manifest_path: &Path,
    weights: impl Fn(&M) -> &str,
) -> Result<(M, Vec<u8>), LoadError> {
    let text = std::fs::read_to_string(manifest_path).map_err(|source| LoadError::Io {
        path: manifest_path.display().to_string(),
        source,
    })?;
    let manifest: M =
        serde_json::from_str(&text).map_err(|e| manifest_err(manifest_path, e.to_string()))?;
    let weights_path: PathBuf = manifest_path
        .parent()
        .unwrap_or(Path::new("."))
        .join(weights(&manifest));
    let bytes = std::fs::read(&weights_path).map_err(|source| LoadError::Io {
        path: weights_path.display().to_string(),
        source,
    })?;
    Ok((manifest, bytes))
}

/// Manifest of the actor this project trained (`sar train`), compiled in.
const BUNDLED_MANIFEST: &str = include_str!("../../weights/td3_apf/manifest.json");
/// Its weights.
const BUNDLED_WEIGHTS: &[u8] = include_bytes!("../../weights/td3_apf/actor.safetensors");

/// The actor this project trained and validated (`policy/weights/td3_apf`), compiled into the
/// binary so that the default guidance needs no files at run time.
///
/// # Errors
/// [`LoadError`] if the committed files are inconsistent (a test loads them).
pub fn bundled() -> Result<LoadedPolicy, LoadError> {
    let path = Path::new("policy/weights/td3_apf/manifest.json");
    let manifest: Manifest =
        serde_json::from_str(BUNDLED_MANIFEST).map_err(|e| manifest_err(path, e.to_string()))?;
    from_parts(manifest, BUNDLED_WEIGHTS, path)
}

/// A learned actor flying through the shared observation builder.
#[derive(Debug, Clone)]
pub struct PolicyGuidance {
    net: Flown,
    norm: manifest::Normalisation,
    depth_in: Vec<f32>,
    lidar_in: Vec<f32>,
    state_in: Vec<f32>,
    name: String,
    decision_hz: Option<f32>,
}

/// What a [`PolicyGuidance`] runs.
#[derive(Debug, Clone)]
enum Flown {
    Actor(Box<SarActor>),
    Fuzzy(Box<crate::fuzzy::FuzzyRuleBase>),
    /// The MLP over `obs::mlp37`'s features.
    Mlp37(Mlp, Box<[f32; MLP37_LEN]>),
}

impl PolicyGuidance {
    /// Wraps a loaded actor (or fuzzy rule base) whose inputs match observation
    /// v[`OBS_VERSION`].
    ///
    /// # Errors
    /// [`LoadError::Architecture`] when the network's inputs do not fit the observation.
    pub fn new(policy: LoadedPolicy) -> Result<Self, LoadError> {
        if policy.manifest.obs_version != OBS_VERSION {
            return Err(LoadError::Architecture(format!(
                "trained on observation v{}, this build makes v{OBS_VERSION}",
                policy.manifest.obs_version
            )));
        }
        let expect = [DEPTH_W * DEPTH_H, SCAN_SECTORS, STATE_LEN];
        let net = match policy.network {
            Network::SarActor(net) => {
                if net.input_lens() != expect || net.depth_shape() != (1, DEPTH_H, DEPTH_W) {
                    return Err(LoadError::Architecture(format!(
                        "network inputs {:?} (depth {:?}) do not match the observation's {expect:?}",
                        net.input_lens(),
                        net.depth_shape()
                    )));
                }
                Flown::Actor(net)
            }
            Network::Fuzzy(f) => Flown::Fuzzy(f),
            Network::Mlp(m) => {
                if m.dims() != (MLP37_LEN, 3) {
                    return Err(LoadError::Architecture(format!(
                        "an mlp flies over the {MLP37_LEN} mlp37 features to 3 actions; this one maps {:?}",
                        m.dims()
                    )));
                }
                Flown::Mlp37(m, Box::new([0.0; MLP37_LEN]))
            }
        };
        let name = format!("policy ({})", policy.manifest.provenance.trained_by);
        Ok(Self {
            norm: policy.manifest.normalisation,
            depth_in: vec![0.0; expect[0]],
            lidar_in: vec![0.0; expect[1]],
            state_in: vec![0.0; expect[2]],
            net,
            name,
            decision_hz: policy.manifest.decision_hz,
        })
    }
}

/// Length of a whole network input: pooled depth, scan, state, in that order.
pub const INPUT_LEN: usize = DEPTH_W * DEPTH_H + SCAN_SECTORS + STATE_LEN;

/// Writes the network inputs for `obs` into `depth`, `lidar` and `state` (each at least as
/// long as the observation's part), normalised as `norm` says. The one place observations
/// become network inputs: flight guidance and the trainer both call it.
pub fn normalise(
    norm: &manifest::Normalisation,
    obs: &Observation,
    depth: &mut [f32],
    lidar: &mut [f32],
    state: &mut [f32],
) {
    for (d, s) in depth.iter_mut().zip(&obs.depth_m) {
        *d = s * norm.depth_scale;
    }
    for (d, s) in lidar.iter_mut().zip(&obs.scan_m) {
        *d = s * norm.lidar_scale;
    }
    for (i, d) in state.iter_mut().take(STATE_LEN).enumerate() {
        let (m, sd) = (
            norm.state_mean.get(i).copied().unwrap_or(0.0),
            norm.state_std.get(i).copied().unwrap_or(1.0),
        );
        *d = (obs.state[i] - m) / sd;
    }
}

/// How a network takes an observation: the three branches' inputs, or the `mlp37` features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputLayout {
    /// Depth, scan and state ([`normalise_row`]), [`INPUT_LEN`] values.
    Branches,
    /// `obs::mlp37`'s features, scaled there ([`MLP37_LEN`] values).
    Mlp37,
}

impl InputLayout {
    /// The layout `arch` takes; `None` for an MLP of another input length.
    pub fn of(arch: &Architecture) -> Option<Self> {
        match arch {
            Architecture::Mlp { input, .. } => (*input == MLP37_LEN).then_some(Self::Mlp37),
            _ => Some(Self::Branches),
        }
    }

    /// Values per row.
    pub fn len(self) -> usize {
        match self {
            Self::Branches => INPUT_LEN,
            Self::Mlp37 => MLP37_LEN,
        }
    }

    /// Always false: a row has values.
    pub fn is_empty(self) -> bool {
        false
    }

    /// Writes `obs` as one row (at least [`InputLayout::len`] long): the one place the trainer
    /// and flight guidance turn observations into network inputs.
    pub fn write(self, norm: &manifest::Normalisation, obs: &Observation, row: &mut [f32]) {
        match self {
            Self::Branches => normalise_row(norm, obs, row),
            Self::Mlp37 => {
                if let Some(r) = row.get_mut(..MLP37_LEN).and_then(|r| r.try_into().ok()) {
                    crate::obs::mlp37(obs, r);
                }
            }
        }
    }
}

/// [`normalise`] into one row of [`INPUT_LEN`] values.
pub fn normalise_row(norm: &manifest::Normalisation, obs: &Observation, row: &mut [f32]) {
    let (depth, rest) = row.split_at_mut(DEPTH_W * DEPTH_H);
    let (lidar, state) = rest.split_at_mut(SCAN_SECTORS);
    normalise(norm, obs, depth, lidar, state);
}

/// The inverse of [`normalise_row`] for the scan and the state (the depth too), so a learner
/// that keeps network rows can still read an observation's features (`train::fuzzy`).
pub fn denormalise_row(norm: &manifest::Normalisation, row: &[f32], obs: &mut Observation) {
    let (depth, rest) = row.split_at(DEPTH_W * DEPTH_H);
    let (lidar, state) = rest.split_at(SCAN_SECTORS);
    let inv = |s: f32| if s != 0.0 { 1.0 / s } else { 0.0 };
    for (o, d) in obs.depth_m.iter_mut().zip(depth) {
        *o = d * inv(norm.depth_scale);
    }
    for (o, l) in obs.scan_m.iter_mut().zip(lidar) {
        *o = l * inv(norm.lidar_scale);
    }
    for (i, (o, x)) in obs.state.iter_mut().zip(state).enumerate() {
        let (m, sd) = (
            norm.state_mean.get(i).copied().unwrap_or(0.0),
            norm.state_std.get(i).copied().unwrap_or(1.0),
        );
        *o = x * sd + m;
    }
}

impl PolicyGuidance {
    /// The same guidance under another name (logs and summaries).
    pub fn named(mut self, name: String) -> Self {
        self.name = name;
        self
    }
}

impl Guidance for PolicyGuidance {
    fn decide(&mut self, obs: &Observation) -> Action {
        let [vx, yaw_rate, vz_up] = match &mut self.net {
            Flown::Actor(net) => {
                normalise(
                    &self.norm,
                    obs,
                    &mut self.depth_in,
                    &mut self.lidar_in,
                    &mut self.state_in,
                );
                net.forward(&self.depth_in, &self.lidar_in, &self.state_in)
            }
            // The rule base reads the observation's potential-field features, not the network
            // inputs.
            Flown::Fuzzy(f) => f.decide(obs),
            Flown::Mlp37(m, x) => {
                InputLayout::Mlp37.write(&self.norm, obs, &mut x[..]);
                let mut a = [0.0; 3];
                m.forward(&x[..], &mut a);
                a
            }
        };
        Action {
            vx,
            yaw_rate,
            vz_up,
        }
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn decision_hz(&self) -> Option<f32> {
        self.decision_hz
    }
}
