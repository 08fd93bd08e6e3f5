//! Batched forward and backward passes of `sar_actor` networks: the actor that flies, and
//! TD3's critics (the same branches, with the action joined at the fusion stage).
//!
//! Convolution blocks ("same" convolutions, stride 1, LeakyReLU, a max-pool by 2 per block)
//! run as im2col patches through the same dense layer code, activations laid out
//! `[row][position][channel]`; the last block's output is flattened channel-major, as the
//! single-sample forward flattens it. Batch norm is held at the identity while training (its
//! exported statistics are mean 0, variance `1 - eps`, scale 1, shift 0, so folding leaves
//! the convolution as trained): TD3's batches come from a replay buffer of old states, whose
//! statistics are not those the actor sees in flight, and the shift and scale a trained batch
//! norm would learn are the convolution's own bias and weights again.
//!
//! What the trainer learns with. Parameters live in one flat vector, in the tensor order and
//! PyTorch layout (`[out][in]`) of the safetensors that [`super::load`] reads, so an optimiser
//! step or a target-network update is one loop, and export is a copy. The matrix products go
//! through `matrixmultiply` (already linked through nalgebra), whose strides express every
//! transpose of the backward pass without copying. A [`Tape`] holds every activation and
//! gradient buffer for one batch size; after the first call nothing allocates.
//!
//! The single-sample forward in [`super::SarActor`] is what flies; a test checks that both give
//! the same actions for the same weights.

use super::init::NamedTensor;
use super::manifest::Architecture;
use super::INPUT_LEN;
use crate::obs::{DEPTH_H, DEPTH_W, SCAN_SECTORS, STATE_LEN};

/// Width of the action the critic takes at its fusion stage.
pub const ACTION_LEN: usize = 3;

/// Which network a [`BatchNet`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Observation to action (tanh head, 3 outputs).
    Actor,
    /// Observation and action to Q (linear head, 1 output).
    Critic,
    /// Observation to `n` linear outputs: a state value (`n = 1`), the Q-values of a
    /// discrete action set, or a stochastic actor's means and log standard deviations.
    Linear(usize),
}

/// Why a network cannot be built as a [`BatchNet`].
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[non_exhaustive]
pub enum BatchError {
    /// Only `sar_actor` networks whose inputs match the observation, with one input channel
    /// per image, have batched passes.
    #[error("batched training needs a sar_actor whose inputs match the observation (variants \"dense\", \"default\"); {0}")]
    Unsupported(&'static str),
    /// A tensor given to [`BatchNet::import`] is missing or has the wrong size.
    #[error("tensor `{0}` is missing or has the wrong size")]
    Tensor(String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Act {
    Tanh,
    Leaky(f32),
    Linear,
}

/// One dense layer: offsets of its weights `[n_out][n_in]` and bias in the flat parameters.
#[derive(Debug, Clone, Copy)]
struct Layer {
    n_in: usize,
    n_out: usize,
    w: usize,
    b: usize,
    act: Act,
}

/// One stage of a convolution stem; activations are `[row][position][channel]` over an
/// `h x w` grid (`h = 1` for the LiDAR's 1-D signal).
#[derive(Debug, Clone, Copy)]
enum Stage {
    /// "Same" convolution, stride 1, kernel `kh x kw`: a dense layer (`n_in = c_in kh kw`,
    /// LeakyReLU) over each position's patch.
    Conv {
        layer: Layer,
        c_in: usize,
        h: usize,
        w: usize,
        kh: usize,
        kw: usize,
    },
    /// Max-pool by `ph x 2`, stride the same (odd edges dropped).
    Pool {
        c: usize,
        h: usize,
        w: usize,
        ph: usize,
    },
}

impl Stage {
    /// Values per row going in.
    fn in_len(&self) -> usize {
        match *self {
            Stage::Conv { c_in, h, w, .. } => c_in * h * w,
            Stage::Pool { c, h, w, .. } => c * h * w,
        }
    }

    /// Positions and channels per row coming out.
    fn out_dims(&self) -> (usize, usize) {
        match *self {
            Stage::Conv { layer, h, w, .. } => (h * w, layer.n_out),
            Stage::Pool { c, h, w, ph } => ((h / ph) * (w / 2), c),
        }
    }
}

/// A `sar_actor`-family network with flat parameters.
#[derive(Debug, Clone)]
pub struct BatchNet {
    role: Role,
    /// Convolution stems of the depth and LiDAR branches (empty: the branch is dense from its
    /// input; the state branch never has one).
    stems: [Vec<Stage>; 3],
    /// Depth, LiDAR and state branches (tanh), then fusion (LeakyReLU) and the head.
    branches: [Vec<Layer>; 3],
    fusion: Vec<Layer>,
    /// Where each branch reads its input in a row: (offset, length).
    inputs: [(usize, usize); 3],
    /// Values per input row: [`INPUT_LEN`] for a `sar_actor`, the input of an MLP.
    row_len: usize,
    /// Every parameter, in [`BatchNet::names`] order.
    pub params: Vec<f32>,
    names: Vec<(String, Vec<usize>, usize)>,
    /// Batch-norm tensors held at the identity: exported, never trained.
    fixed: Vec<NamedTensor>,
}

/// Where each branch reads its input in a row of [`INPUT_LEN`] values.
const BRANCH_INPUT: [(usize, usize); 3] = [
    (0, DEPTH_W * DEPTH_H),
    (DEPTH_W * DEPTH_H, SCAN_SECTORS),
    (DEPTH_W * DEPTH_H + SCAN_SECTORS, STATE_LEN),
];
const BRANCH_NAMES: [&str; 3] = ["depth", "lidar", "state"];

impl BatchNet {
    /// A network of `arch`'s widths, initialised as PyTorch does (uniform in `+-1/sqrt(n_in)`,
    /// weights then bias, layer by layer) from `uniform(lo, hi)`.
    ///
    /// # Errors
    /// [`BatchError::Unsupported`] for convolutions, batch norm, an MLP or mismatched inputs.
    pub fn new(
        arch: &Architecture,
        role: Role,
        uniform: &mut dyn FnMut(f64, f64) -> f64,
    ) -> Result<Self, BatchError> {
        if let Architecture::Mlp {
            input,
            hidden,
            output,
        } = arch
        {
            return Self::mlp(*input, hidden, *output, role, uniform);
        }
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
            return Err(BatchError::Unsupported("got a fuzzy rule base"));
        };
        // The backward pass reads the LeakyReLU's derivative from the sign of its output.
        if !(*leaky_relu_slope > 0.0 && *leaky_relu_slope <= 1.0) {
            return Err(BatchError::Unsupported(
                "leaky_relu_slope must be in (0, 1]",
            ));
        }
        if depth.channels != 1 || lidar.channels != 1 {
            return Err(BatchError::Unsupported("images must have one channel"));
        }
        if (!depth.blocks.is_empty() && depth.fc.is_empty())
            || (!lidar.blocks.is_empty() && lidar.fc.is_empty())
        {
            return Err(BatchError::Unsupported(
                "a branch with convolutions needs a dense layer after them",
            ));
        }
        if depth.channels * depth.height * depth.width != BRANCH_INPUT[0].1
            || lidar.channels * lidar.length != BRANCH_INPUT[1].1
            || state.size != BRANCH_INPUT[2].1
        {
            return Err(BatchError::Unsupported(
                "its inputs do not match the observation",
            ));
        }
        let mut params = Vec::new();
        let mut names = Vec::new();
        let mut fixed = Vec::new();
        // PyTorch's default initialisation of a convolution is the same bound over its fan-in.
        let mut layer = |name: String, shape: Vec<usize>, act: Act| {
            let (n_out, n_in) = (shape[0], shape[1..].iter().product::<usize>());
            let k = 1.0 / (n_in as f64).sqrt();
            let w = params.len();
            params.extend((0..n_in * n_out).map(|_| uniform(-k, k) as f32));
            let b = params.len();
            params.extend((0..n_out).map(|_| uniform(-k, k) as f32));
            names.push((format!("{name}.weight"), shape, w));
            names.push((format!("{name}.bias"), vec![n_out], b));
            Layer {
                n_in,
                n_out,
                w,
                b,
                act,
            }
        };
        let leaky = Act::Leaky(*leaky_relu_slope);
        let mut stems: [Vec<Stage>; 3] = Default::default();
        // (blocks, 2-D, kernel height, kernel width, grid height, grid width)
        let grids = [
            (
                &depth.blocks,
                true,
                depth.kernel,
                depth.kernel,
                depth.height,
                depth.width,
            ),
            (&lidar.blocks, false, 1, lidar.kernel, 1, lidar.length),
        ];
        let mut flat_len = [BRANCH_INPUT[0].1, BRANCH_INPUT[1].1, BRANCH_INPUT[2].1];
        for (i, &(blocks, two_d, kh, kw, mut h, mut w)) in grids.iter().enumerate() {
            if kh % 2 == 0 || kw % 2 == 0 {
                return Err(BatchError::Unsupported("kernels must be odd"));
            }
            let ph = if two_d { 2 } else { 1 };
            let mut c = 1;
            for (bi, block) in blocks.iter().enumerate() {
                for (ci, &co) in block.iter().enumerate() {
                    let name = format!("{}.block{bi}.conv{ci}", BRANCH_NAMES[i]);
                    // PyTorch's weight shapes: [out][in][kh][kw], [out][in][k] in 1-D.
                    let shape = if two_d {
                        vec![co, c, kh, kw]
                    } else {
                        vec![co, c, kw]
                    };
                    let l = layer(name.clone(), shape, leaky);
                    if *batch_norm {
                        for (s, v) in [
                            ("weight", 1.0),
                            ("bias", 0.0),
                            ("running_mean", 0.0),
                            ("running_var", 1.0 - *bn_eps),
                        ] {
                            fixed.push((format!("{name}.bn.{s}"), vec![co], vec![v; co]));
                        }
                    }
                    stems[i].push(Stage::Conv {
                        layer: l,
                        c_in: c,
                        h,
                        w,
                        kh,
                        kw,
                    });
                    c = co;
                }
                stems[i].push(Stage::Pool { c, h, w, ph });
                h /= ph;
                w /= 2;
                if h == 0 || w == 0 {
                    return Err(BatchError::Unsupported("an input pooled to nothing"));
                }
            }
            flat_len[i] = c * h * w;
        }
        let widths = [&depth.fc, &lidar.fc, &state.fc];
        let mut branches: [Vec<Layer>; 3] = Default::default();
        let mut fusion_in = if role == Role::Critic { ACTION_LEN } else { 0 };
        for (i, fc) in widths.iter().enumerate() {
            let mut n_in = flat_len[i];
            for (j, &o) in fc.iter().enumerate() {
                branches[i].push(layer(
                    format!("{}.fc{j}", BRANCH_NAMES[i]),
                    vec![o, n_in],
                    Act::Tanh,
                ));
                n_in = o;
            }
            fusion_in += n_in;
        }
        let mut fusion_layers = Vec::new();
        let mut n_in = fusion_in;
        for (j, &o) in fusion.iter().enumerate() {
            let act = Act::Leaky(*leaky_relu_slope);
            fusion_layers.push(layer(format!("fusion.fc{j}"), vec![o, n_in], act));
            n_in = o;
        }
        let (out, act) = match role {
            Role::Actor => (3, Act::Tanh),
            Role::Critic => (1, Act::Linear),
            Role::Linear(0) => return Err(BatchError::Unsupported("a head of no outputs")),
            Role::Linear(n) => (n, Act::Linear),
        };
        fusion_layers.push(layer("head".into(), vec![out, n_in], act));
        Ok(Self {
            role,
            stems,
            branches,
            fusion: fusion_layers,
            inputs: BRANCH_INPUT,
            row_len: INPUT_LEN,
            params,
            names,
            fixed,
        })
    }

    /// An MLP over a flat row of `input` values (`Architecture::Mlp`). The actor is what
    /// `policy::net` flies: `hidden` tanh layers (`mlp.fc{j}`), a tanh `head` of `output`.
    /// `Role::Linear(n)` has the same hidden layers and a linear head of `n`. A critic is the
    /// usual one over the joined observation and action: `hidden` LeakyReLU (0.01) layers
    /// (`fusion.fc{j}`) and a linear head; joining the action after tanh layers of the
    /// observation alone would leave Q linear in the action.
    fn mlp(
        input: usize,
        hidden: &[usize],
        output: usize,
        role: Role,
        uniform: &mut dyn FnMut(f64, f64) -> f64,
    ) -> Result<Self, BatchError> {
        if input == 0 || hidden.contains(&0) {
            return Err(BatchError::Unsupported("an mlp layer of no width"));
        }
        let mut params = Vec::new();
        let mut names = Vec::new();
        let mut layer = |name: String, n_in: usize, n_out: usize, act: Act| {
            let k = 1.0 / (n_in as f64).sqrt();
            let w = params.len();
            params.extend((0..n_in * n_out).map(|_| uniform(-k, k) as f32));
            let b = params.len();
            params.extend((0..n_out).map(|_| uniform(-k, k) as f32));
            names.push((format!("{name}.weight"), vec![n_out, n_in], w));
            names.push((format!("{name}.bias"), vec![n_out], b));
            Layer {
                n_in,
                n_out,
                w,
                b,
                act,
            }
        };
        let mut branches: [Vec<Layer>; 3] = Default::default();
        let mut fusion = Vec::new();
        let mut n_in = input;
        match role {
            Role::Critic => {
                n_in += ACTION_LEN;
                for (j, &o) in hidden.iter().enumerate() {
                    fusion.push(layer(format!("fusion.fc{j}"), n_in, o, Act::Leaky(0.01)));
                    n_in = o;
                }
                fusion.push(layer("head".into(), n_in, 1, Act::Linear));
            }
            Role::Actor | Role::Linear(_) => {
                for (j, &o) in hidden.iter().enumerate() {
                    branches[2].push(layer(format!("mlp.fc{j}"), n_in, o, Act::Tanh));
                    n_in = o;
                }
                let (out, act) = match role {
                    Role::Linear(0) => return Err(BatchError::Unsupported("a head of no outputs")),
                    Role::Linear(n) => (n, Act::Linear),
                    _ => (output, Act::Tanh),
                };
                fusion.push(layer("head".into(), n_in, out, act));
            }
        }
        Ok(Self {
            role,
            stems: Default::default(),
            branches,
            fusion,
            inputs: [(0, 0), (0, 0), (0, input)],
            row_len: input,
            params,
            names,
            fixed: Vec::new(),
        })
    }

    /// Values per input row.
    pub fn row_len(&self) -> usize {
        self.row_len
    }

    /// Actor or critic.
    pub fn role(&self) -> Role {
        self.role
    }

    /// Outputs per row: 3 for the actor, 1 for a critic, `n` for `Linear(n)`.
    pub fn out_len(&self) -> usize {
        self.fusion.last().map_or(0, |l| l.n_out)
    }

    /// Tensor names with their shapes, in parameter order.
    pub fn names(&self) -> impl Iterator<Item = (&str, &[usize])> {
        self.names
            .iter()
            .map(|(n, s, _)| (n.as_str(), s.as_slice()))
    }

    /// Whether a branch has convolutions.
    pub fn has_convolutions(&self) -> bool {
        self.stems.iter().any(|s| !s.is_empty())
    }

    /// The parameters as named tensors (PyTorch layout), with the identity batch norms, ready
    /// for `init::to_safetensors`.
    pub fn export(&self) -> Vec<NamedTensor> {
        let mut v: Vec<NamedTensor> = self
            .names
            .iter()
            .map(|(n, shape, off)| {
                let len: usize = shape.iter().product();
                (
                    n.clone(),
                    shape.clone(),
                    self.params[*off..off + len].to_vec(),
                )
            })
            .collect();
        v.extend(self.fixed.iter().cloned());
        v
    }

    /// Sets every parameter from `get(prefix + name)`.
    ///
    /// # Errors
    /// [`BatchError::Tensor`] naming the first missing or mis-sized tensor (nothing is changed
    /// then).
    pub fn import(
        &mut self,
        prefix: &str,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> Result<(), BatchError> {
        let mut staged = self.params.clone();
        for (n, shape, off) in &self.names {
            let key = format!("{prefix}{n}");
            let len: usize = shape.iter().product();
            match get(&key) {
                Some(v) if v.len() == len => staged[*off..off + len].copy_from_slice(&v),
                _ => return Err(BatchError::Tensor(key)),
            }
        }
        self.params = staged;
        Ok(())
    }

    /// Polyak averaging: `self = (1 - tau) self + tau other` (same layout).
    pub fn soft_update(&mut self, other: &BatchNet, tau: f32) {
        for (a, b) in self.params.iter_mut().zip(&other.params) {
            *a += tau * (b - *a);
        }
    }

    /// Runs a batch: `x` holds rows of [`BatchNet::row_len`] normalised inputs, `action` (critics
    /// only) rows of [`ACTION_LEN`]. Returns the outputs, `[rows][out_len]`, which stay in
    /// `tape` for [`BatchNet::backward`].
    ///
    /// # Panics
    /// If `x` is not a whole number of rows, or a critic gets no action of as many rows; both
    /// are programming errors of the trainer, never input.
    pub fn forward<'t>(&self, x: &[f32], action: Option<&[f32]>, tape: &'t mut Tape) -> &'t [f32] {
        assert!(x.len().is_multiple_of(self.row_len), "whole rows");
        let rows = x.len() / self.row_len;
        tape.fit(self, rows);
        let fusion_in = self.fusion[0].n_in;
        let mut col = 0;
        for (i, layers) in self.branches.iter().enumerate() {
            let (start, _) = self.inputs[i];
            let stem = !self.stems[i].is_empty();
            if stem {
                self.stem_forward(i, &x[start..], rows, tape);
            }
            for (j, l) in layers.iter().enumerate() {
                let (prev, rest) = tape.branch_out[i].split_at_mut(j);
                let out = &mut rest[0];
                match prev.last() {
                    None if stem => self.layer_forward(l, &tape.flat[i], l.n_in, rows, out),
                    None => self.layer_forward(l, &x[start..], self.row_len, rows, out),
                    Some(h) => self.layer_forward(l, h, l.n_in, rows, out),
                }
            }
            let (emb, h) = match layers.last() {
                Some(l) => (l.n_out, &tape.branch_out[i][layers.len() - 1][..]),
                None => (self.inputs[i].1, &x[start.min(x.len())..]),
            };
            let stride = if layers.is_empty() { self.row_len } else { emb };
            for r in 0..rows {
                tape.concat[r * fusion_in + col..r * fusion_in + col + emb]
                    .copy_from_slice(&h[r * stride..r * stride + emb]);
            }
            col += emb;
        }
        if self.role == Role::Critic {
            let a = action.expect("a critic needs the action");
            assert_eq!(a.len(), rows * ACTION_LEN, "one action per row");
            for r in 0..rows {
                tape.concat[r * fusion_in + col..r * fusion_in + col + ACTION_LEN]
                    .copy_from_slice(&a[r * ACTION_LEN..(r + 1) * ACTION_LEN]);
            }
        }
        for (j, l) in self.fusion.iter().enumerate() {
            let (prev, rest) = tape.fusion_out.split_at_mut(j);
            let input = prev.last().map_or(&tape.concat[..], |h| &h[..]);
            self.layer_forward(l, input, l.n_in, rows, &mut rest[0]);
        }
        let last = tape.fusion_out.len() - 1;
        &tape.fusion_out[last][..rows * self.out_len()]
    }

    /// Back-propagates `d_out` (the loss gradient of the outputs of the last
    /// [`BatchNet::forward`] on `x`, `[rows][out_len]`). Writes the parameter gradients to
    /// `grads` (same layout as `params`) when given, and a critic's action gradient,
    /// `[rows][3]`, to `d_action` when given. Without `grads`, the branches are skipped.
    pub fn backward(
        &self,
        x: &[f32],
        tape: &mut Tape,
        d_out: &[f32],
        mut grads: Option<&mut [f32]>,
        d_action: Option<&mut [f32]>,
    ) {
        let rows = tape.rows;
        let n = self.fusion.len();
        tape.d_fusion[n - 1][..d_out.len()].copy_from_slice(d_out);
        for j in (0..n).rev() {
            let l = &self.fusion[j];
            let (d_prev, d_rest) = tape.d_fusion.split_at_mut(j);
            let d_in = match d_prev.last_mut() {
                Some(d) => &mut d[..],
                None => &mut tape.d_concat[..],
            };
            let input = if j == 0 {
                &tape.concat[..]
            } else {
                &tape.fusion_out[j - 1][..]
            };
            self.layer_backward(
                l,
                input,
                l.n_in,
                rows,
                &tape.fusion_out[j],
                &mut d_rest[0],
                grads.as_deref_mut(),
                Some(d_in),
            );
        }
        let fusion_in = self.fusion[0].n_in;
        if let Some(da) = d_action {
            let col = fusion_in - ACTION_LEN;
            for r in 0..rows {
                da[r * ACTION_LEN..(r + 1) * ACTION_LEN]
                    .copy_from_slice(&tape.d_concat[r * fusion_in + col..r * fusion_in + col + 3]);
            }
        }
        let Some(grads) = grads else { return };
        let mut col = 0;
        for (i, layers) in self.branches.iter().enumerate() {
            let Some(last) = layers.last() else {
                col += self.inputs[i].1;
                continue;
            };
            let emb = last.n_out;
            let d_last = &mut tape.d_branch[i][layers.len() - 1];
            for r in 0..rows {
                d_last[r * emb..(r + 1) * emb].copy_from_slice(
                    &tape.d_concat[r * fusion_in + col..r * fusion_in + col + emb],
                );
            }
            col += emb;
            let stem = !self.stems[i].is_empty();
            for j in (0..layers.len()).rev() {
                let l = &layers[j];
                let (d_prev, d_rest) = tape.d_branch[i].split_at_mut(j);
                let (input, ld): (&[f32], usize) = match j {
                    0 if stem => (&tape.flat[i], l.n_in),
                    0 => (&x[self.inputs[i].0..], self.row_len),
                    _ => (&tape.branch_out[i][j - 1], l.n_in),
                };
                // The observation needs no gradient; a convolution stem's output does.
                let d_in = match d_prev.last_mut() {
                    Some(d) => Some(&mut d[..]),
                    None if stem => Some(&mut tape.d_flat[i][..]),
                    None => None,
                };
                self.layer_backward(
                    l,
                    input,
                    ld,
                    rows,
                    &tape.branch_out[i][j],
                    &mut d_rest[0],
                    Some(&mut *grads),
                    d_in,
                );
            }
            if stem {
                self.stem_backward(i, rows, tape, grads);
            }
        }
    }

    /// Runs branch `i`'s convolution stem on its input `x` (row stride `row_len`, one
    /// channel) and leaves the result flattened channel-major in `tape.flat[i]`.
    fn stem_forward(&self, i: usize, x: &[f32], rows: usize, tape: &mut Tape) {
        let stages = &self.stems[i];
        let bufs = &mut tape.stem[i];
        for (s, stage) in stages.iter().enumerate() {
            let (prev, rest) = bufs.split_at_mut(s);
            let cur = &mut rest[0];
            let (src, stride): (&[f32], usize) = match prev.last() {
                Some(p) => (&p.out, stage.in_len()),
                None => (x, self.row_len),
            };
            match *stage {
                Stage::Conv {
                    layer,
                    c_in,
                    h,
                    w,
                    kh,
                    kw,
                } => {
                    im2col(src, stride, rows, c_in, (h, w), (kh, kw), &mut cur.col);
                    self.layer_forward(&layer, &cur.col, layer.n_in, rows * h * w, &mut cur.out);
                }
                Stage::Pool { c, h, w, ph } => {
                    maxpool(src, stride, rows, c, (h, w), ph, &mut cur.out, &mut cur.arg);
                }
            }
        }
        let Some((last, out)) = stages.last().zip(bufs.last()) else {
            return;
        };
        let (p, c) = last.out_dims();
        let flat = &mut tape.flat[i];
        for r in 0..rows {
            let (src, dst) = (&out.out[r * p * c..], &mut flat[r * p * c..]);
            for pos in 0..p {
                for ch in 0..c {
                    dst[ch * p + pos] = src[pos * c + ch];
                }
            }
        }
    }

    /// Back-propagates `tape.d_flat[i]` through branch `i`'s stem, adding nothing to the
    /// input (the observation needs no gradient).
    fn stem_backward(&self, i: usize, rows: usize, tape: &mut Tape, grads: &mut [f32]) {
        let stages = &self.stems[i];
        let bufs = &mut tape.stem[i];
        let (Some(last), Some(out)) = (stages.last(), bufs.last_mut()) else {
            return;
        };
        let (p, c) = last.out_dims();
        let d_flat = &tape.d_flat[i];
        for r in 0..rows {
            let (src, dst) = (&d_flat[r * p * c..], &mut out.d_out[r * p * c..]);
            for pos in 0..p {
                for ch in 0..c {
                    dst[pos * c + ch] = src[ch * p + pos];
                }
            }
        }
        for (s, stage) in stages.iter().enumerate().rev() {
            let (prev, rest) = bufs.split_at_mut(s);
            let StageBuf {
                col,
                out,
                d_out,
                d_col,
                arg,
            } = &mut rest[0];
            match *stage {
                Stage::Conv {
                    layer,
                    c_in,
                    h,
                    w,
                    kh,
                    kw,
                } => {
                    let d_x = prev.last_mut();
                    let n = rows * h * w;
                    self.layer_backward(
                        &layer,
                        col,
                        layer.n_in,
                        n,
                        out,
                        d_out,
                        Some(&mut *grads),
                        d_x.is_some().then_some(&mut d_col[..]),
                    );
                    if let Some(d_x) = d_x {
                        col2im(d_col, rows, c_in, (h, w), (kh, kw), &mut d_x.d_out);
                    }
                }
                Stage::Pool { .. } => {
                    // A pool always follows a convolution.
                    let Some(d_x) = prev.last_mut() else { continue };
                    let in_len = stage.in_len();
                    let (po, c) = stage.out_dims();
                    d_x.d_out[..rows * in_len].fill(0.0);
                    for r in 0..rows {
                        let base = r * po * c;
                        for k in base..base + po * c {
                            d_x.d_out[r * in_len + arg[k] as usize] += d_out[k];
                        }
                    }
                }
            }
        }
    }

    /// `out = act(x W^T + b)` for `rows` rows of `x` (row stride `ld`).
    fn layer_forward(&self, l: &Layer, x: &[f32], ld: usize, rows: usize, out: &mut [f32]) {
        let b = &self.params[l.b..l.b + l.n_out];
        for r in 0..rows {
            out[r * l.n_out..(r + 1) * l.n_out].copy_from_slice(b);
        }
        let w = &self.params[l.w..l.w + l.n_in * l.n_out];
        // B[i][o] = W[o][i]: the transpose, by strides.
        gemm(
            rows,
            l.n_in,
            l.n_out,
            Mat::new(x, ld, 1),
            Mat::new(w, 1, l.n_in),
            1.0,
            MatMut::new(out, l.n_out, 1),
        );
        let out = &mut out[..rows * l.n_out];
        match l.act {
            Act::Tanh => super::kernels::tanh(out),
            Act::Leaky(s) => super::kernels::leaky_relu(out, s),
            Act::Linear => {}
        }
    }

    /// Given `d_y` (gradient of the layer's output `y`), turns it into the pre-activation
    /// gradient in place, writes the weight and bias gradients to `grads` and the input
    /// gradient to `d_x` (each only when given).
    #[allow(clippy::too_many_arguments)]
    fn layer_backward(
        &self,
        l: &Layer,
        x: &[f32],
        ld: usize,
        rows: usize,
        y: &[f32],
        d_y: &mut [f32],
        grads: Option<&mut [f32]>,
        d_x: Option<&mut [f32]>,
    ) {
        let len = rows * l.n_out;
        let d_z = &mut d_y[..len];
        match l.act {
            Act::Tanh => d_z
                .iter_mut()
                .zip(&y[..len])
                .for_each(|(d, y)| *d *= 1.0 - y * y),
            // The sign of the output is the sign of the input (slope > 0).
            // A select, not a conditional store, so that the loop vectorises.
            Act::Leaky(s) => d_z
                .iter_mut()
                .zip(&y[..len])
                .for_each(|(d, y)| *d = if *y < 0.0 { *d * s } else { *d }),
            Act::Linear => {}
        }
        let d_z = &d_y[..len];
        if let Some(g) = grads {
            // dW[o][i] = sum_r dZ[r][o] x[r][i]
            gemm(
                l.n_out,
                rows,
                l.n_in,
                Mat::new(d_z, 1, l.n_out),
                Mat::new(x, ld, 1),
                0.0,
                MatMut::new(&mut g[l.w..l.w + l.n_in * l.n_out], l.n_in, 1),
            );
            let gb = &mut g[l.b..l.b + l.n_out];
            gb.fill(0.0);
            for r in d_z.chunks_exact(l.n_out) {
                gb.iter_mut().zip(r).for_each(|(g, d)| *g += d);
            }
        }
        if let Some(d_x) = d_x {
            // dX[r][i] = sum_o dZ[r][o] W[o][i]
            gemm(
                rows,
                l.n_out,
                l.n_in,
                Mat::new(d_z, l.n_out, 1),
                Mat::new(&self.params[l.w..l.w + l.n_in * l.n_out], l.n_in, 1),
                0.0,
                MatMut::new(d_x, l.n_in, 1),
            );
        }
    }
}

/// Buffers of one convolution-stem stage.
#[derive(Debug, Default)]
struct StageBuf {
    /// A convolution's im2col patches, `[row][position][patch]`.
    col: Vec<f32>,
    /// Output, `[row][position][channel]`.
    out: Vec<f32>,
    /// Gradient of the output (pre-activation after the backward pass).
    d_out: Vec<f32>,
    /// Gradient of the patches.
    d_col: Vec<f32>,
    /// A pool's chosen input, as an index into its row.
    arg: Vec<u32>,
}

/// Activations and gradient buffers of one network for one batch size.
#[derive(Debug, Default)]
pub struct Tape {
    rows: usize,
    stem: [Vec<StageBuf>; 3],
    flat: [Vec<f32>; 3],
    d_flat: [Vec<f32>; 3],
    branch_out: [Vec<Vec<f32>>; 3],
    d_branch: [Vec<Vec<f32>>; 3],
    concat: Vec<f32>,
    d_concat: Vec<f32>,
    fusion_out: Vec<Vec<f32>>,
    d_fusion: Vec<Vec<f32>>,
}

impl Tape {
    /// Sizes the buffers for `rows` rows of `net` (allocates only when they grow).
    fn fit(&mut self, net: &BatchNet, rows: usize) {
        self.rows = rows;
        let size = |bufs: &mut Vec<Vec<f32>>, layers: &[Layer]| {
            bufs.resize_with(layers.len(), Vec::new);
            for (b, l) in bufs.iter_mut().zip(layers) {
                if b.len() < rows * l.n_out {
                    b.resize(rows * l.n_out, 0.0);
                }
            }
        };
        for i in 0..3 {
            size(&mut self.branch_out[i], &net.branches[i]);
            size(&mut self.d_branch[i], &net.branches[i]);
            let stages = &net.stems[i];
            self.stem[i].resize_with(stages.len(), StageBuf::default);
            for (b, st) in self.stem[i].iter_mut().zip(stages) {
                let (p, c) = st.out_dims();
                grow(&mut b.out, rows * p * c);
                grow(&mut b.d_out, rows * p * c);
                match *st {
                    Stage::Conv { layer, .. } => {
                        grow(&mut b.col, rows * p * layer.n_in);
                        grow(&mut b.d_col, rows * p * layer.n_in);
                    }
                    Stage::Pool { .. } => {
                        if b.arg.len() < rows * p * c {
                            b.arg.resize(rows * p * c, 0);
                        }
                    }
                }
            }
            let flat = stages.last().map_or(0, |st| {
                let (p, c) = st.out_dims();
                p * c
            });
            grow(&mut self.flat[i], rows * flat);
            grow(&mut self.d_flat[i], rows * flat);
        }
        size(&mut self.fusion_out, &net.fusion);
        size(&mut self.d_fusion, &net.fusion);
        let fusion_in = net.fusion[0].n_in;
        for b in [&mut self.concat, &mut self.d_concat] {
            if b.len() < rows * fusion_in {
                b.resize(rows * fusion_in, 0.0);
            }
        }
    }
}

/// Grows `v` to at least `n` zeros (never shrinks, so a tape allocates only once).
fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// Patches of a "same" convolution: `src` rows (stride `stride`) of `[position][channel]`
/// over an `h x w` grid, to `col` rows of `[position][c_in][kh][kw]`, zero outside the grid.
fn im2col(
    src: &[f32],
    stride: usize,
    rows: usize,
    c_in: usize,
    (h, w): (usize, usize),
    (kh, kw): (usize, usize),
    col: &mut [f32],
) {
    let k = c_in * kh * kw;
    let (py, px) = (kh / 2, kw / 2);
    for r in 0..rows {
        let s = &src[r * stride..];
        for y in 0..h {
            for x in 0..w {
                let patch = &mut col[((r * h + y) * w + x) * k..][..k];
                for ci in 0..c_in {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let (iy, ix) = ((y + ky).wrapping_sub(py), (x + kx).wrapping_sub(px));
                            patch[(ci * kh + ky) * kw + kx] = if iy < h && ix < w {
                                s[(iy * w + ix) * c_in + ci]
                            } else {
                                0.0
                            };
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col`]: sums patch gradients back onto `dst` rows of
/// `[position][channel]` (contiguous), which it overwrites.
fn col2im(
    d_col: &[f32],
    rows: usize,
    c_in: usize,
    (h, w): (usize, usize),
    (kh, kw): (usize, usize),
    dst: &mut [f32],
) {
    let k = c_in * kh * kw;
    let (py, px) = (kh / 2, kw / 2);
    let len = h * w * c_in;
    dst[..rows * len].fill(0.0);
    for r in 0..rows {
        let d = &mut dst[r * len..(r + 1) * len];
        for y in 0..h {
            for x in 0..w {
                let patch = &d_col[((r * h + y) * w + x) * k..][..k];
                for ci in 0..c_in {
                    for ky in 0..kh {
                        for kx in 0..kw {
                            let (iy, ix) = ((y + ky).wrapping_sub(py), (x + kx).wrapping_sub(px));
                            if iy < h && ix < w {
                                d[(iy * w + ix) * c_in + ci] += patch[(ci * kh + ky) * kw + kx];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Max-pool by `ph x 2` of `src` rows (stride `stride`) of `[position][channel]`; `arg`
/// keeps each output's input index within its row (the first of equal maxima, as
/// `kernels::maxpool2d` keeps the value).
#[allow(clippy::too_many_arguments)]
fn maxpool(
    src: &[f32],
    stride: usize,
    rows: usize,
    c: usize,
    (h, w): (usize, usize),
    ph: usize,
    out: &mut [f32],
    arg: &mut [u32],
) {
    let (oh, ow) = (h / ph, w / 2);
    for r in 0..rows {
        let s = &src[r * stride..];
        for y in 0..oh {
            for x in 0..ow {
                for ch in 0..c {
                    let mut best = (f32::NEG_INFINITY, 0usize);
                    for dy in 0..ph {
                        for dx in 0..2 {
                            let idx = ((ph * y + dy) * w + 2 * x + dx) * c + ch;
                            if s[idx] > best.0 || idx == ((ph * y) * w + 2 * x) * c + ch {
                                best = (s[idx], idx);
                            }
                        }
                    }
                    let o = ((r * oh + y) * ow + x) * c + ch;
                    out[o] = best.0;
                    arg[o] = best.1 as u32;
                }
            }
        }
    }
}

/// A read-only strided matrix view.
pub(crate) struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    pub(crate) fn new(data: &'a [f32], rs: usize, cs: usize) -> Self {
        Self { data, rs, cs }
    }
}

/// A writable strided matrix view.
pub(crate) struct MatMut<'a> {
    data: &'a mut [f32],
    rs: usize,
    cs: usize,
}

impl<'a> MatMut<'a> {
    pub(crate) fn new(data: &'a mut [f32], rs: usize, cs: usize) -> Self {
        Self { data, rs, cs }
    }
}

/// Highest index + 1 that an `r x c` view with strides `rs`, `cs` touches.
fn extent(r: usize, c: usize, rs: usize, cs: usize) -> usize {
    if r == 0 || c == 0 {
        0
    } else {
        (r - 1) * rs + (c - 1) * cs + 1
    }
}

/// `C (m x n) = A (m x k) B (k x n) + beta C`.
pub(crate) fn gemm(m: usize, k: usize, n: usize, a: Mat, b: Mat, beta: f32, c: MatMut) {
    // The bounds that make the raw-pointer call below sound.
    assert!(extent(m, k, a.rs, a.cs) <= a.data.len(), "A out of bounds");
    assert!(extent(k, n, b.rs, b.cs) <= b.data.len(), "B out of bounds");
    assert!(extent(m, n, c.rs, c.cs) <= c.data.len(), "C out of bounds");
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: every element the product reads or writes lies inside the slices (checked
    // above); `c` is borrowed mutably, so it aliases neither `a` nor `b`.
    unsafe {
        matrixmultiply::sgemm(
            m,
            k,
            n,
            1.0,
            a.data.as_ptr(),
            a.rs as isize,
            a.cs as isize,
            b.data.as_ptr(),
            b.rs as isize,
            b.cs as isize,
            beta,
            c.data.as_mut_ptr(),
            c.rs as isize,
            c.cs as isize,
        );
    }
}

/// Adam over one flat parameter vector (PyTorch's defaults: betas 0.9, 0.999, eps 1e-8).
#[derive(Debug, Clone)]
pub struct Adam {
    /// First moments.
    pub m: Vec<f32>,
    /// Second moments.
    pub v: Vec<f32>,
    /// Steps taken.
    pub t: i32,
    /// Learning rate.
    pub lr: f64,
}

impl Adam {
    const B1: f64 = 0.9;
    const B2: f64 = 0.999;
    const EPS: f64 = 1e-8;

    /// Zero moments for `n` parameters.
    pub fn new(n: usize, lr: f64) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
            lr,
        }
    }

    /// One step of `params` down `grads`.
    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        self.t += 1;
        let c1 = (1.0 - Self::B1.powi(self.t)) as f32;
        let c2 = (1.0 - Self::B2.powi(self.t)) as f32;
        let (b1, b2) = (Self::B1 as f32, Self::B2 as f32);
        let (lr, eps) = (self.lr as f32, Self::EPS as f32);
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            *p -= lr * (*m / c1) / ((*v / c2).sqrt() + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::net::init::variant;

    fn lcg(seed: u64) -> impl FnMut(f64, f64) -> f64 {
        let mut s = seed;
        move |lo, hi| {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
        }
    }

    fn rows(n: usize) -> Vec<f32> {
        rows_of(n, INPUT_LEN)
    }

    fn rows_of(n: usize, len: usize) -> Vec<f32> {
        (0..n * len)
            .map(|i| ((i * 37 % 101) as f32 / 50.0 - 1.0) * 0.8)
            .collect()
    }

    /// Loss = sum of outputs times fixed weights; its gradient checked by central differences.
    #[test]
    fn gradients_match_finite_differences() {
        for (name, role) in [
            ("dense", Role::Actor),
            ("dense", Role::Critic),
            ("default", Role::Actor),
            ("default", Role::Critic),
            ("dense", Role::Linear(1)),
            ("dense", Role::Linear(6)),
            ("mlp37", Role::Actor),
            ("mlp37", Role::Critic),
            ("mlp37", Role::Linear(6)),
        ] {
            let arch = variant(name).expect("variant");
            let mut net = BatchNet::new(&arch, role, &mut lcg(7)).expect("net");
            let n = 3;
            let x = rows_of(n, net.row_len());
            let a: Vec<f32> = (0..n * 3).map(|i| (i as f32 * 0.3).sin() * 0.9).collect();
            let act = (role == Role::Critic).then_some(&a[..]);
            let mut tape = Tape::default();
            let out_len = net.out_len();
            let wts: Vec<f32> = (0..n * out_len).map(|i| 1.0 + i as f32 * 0.1).collect();
            let loss = |net: &BatchNet, tape: &mut Tape, a: Option<&[f32]>| -> f64 {
                let y = net.forward(&x, a, tape);
                y.iter().zip(&wts).map(|(y, w)| f64::from(y * w)).sum()
            };
            let _ = loss(&net, &mut tape, act);
            let mut grads = vec![0.0; net.params.len()];
            let mut d_a = vec![0.0; n * 3];
            net.backward(
                &x,
                &mut tape,
                &wts,
                Some(&mut grads),
                (role == Role::Critic).then_some(&mut d_a[..]),
            );
            let eps = 1e-3f32;
            // A spread over every layer, and the first weights of every tensor (the smaller
            // convolutions would otherwise fall between the steps).
            let mut probe: Vec<usize> = (0..net.params.len())
                .step_by(net.params.len() / 97)
                .collect();
            probe.extend(net.names.iter().map(|(_, _, off)| *off));
            for p in probe {
                let orig = net.params[p];
                net.params[p] = orig + eps;
                let up = loss(&net, &mut tape, act);
                net.params[p] = orig - eps;
                let down = loss(&net, &mut tape, act);
                net.params[p] = orig;
                let numeric = (up - down) / (2.0 * f64::from(eps));
                let err = (numeric - f64::from(grads[p])).abs();
                assert!(
                    err < 2e-3 * (1.0 + numeric.abs()),
                    "{name} {role:?} param {p}: numeric {numeric}, analytic {}",
                    grads[p]
                );
            }
            if role == Role::Critic {
                for k in 0..n * 3 {
                    let mut ap = a.clone();
                    ap[k] += eps;
                    let up = loss(&net, &mut tape, Some(&ap));
                    ap[k] -= 2.0 * eps;
                    let down = loss(&net, &mut tape, Some(&ap));
                    let numeric = (up - down) / (2.0 * f64::from(eps));
                    assert!(
                        (numeric - f64::from(d_a[k])).abs() < 2e-3 * (1.0 + numeric.abs()),
                        "action {k}: numeric {numeric}, analytic {}",
                        d_a[k]
                    );
                }
            }
        }
    }

    /// The batched forward that trains against the single-sample forward that flies, through
    /// the safetensors export and the loader (batch norm folded).
    #[test]
    fn batched_actor_matches_the_flying_one() {
        use crate::net::{from_parts, init, Network};
        for name in ["dense", "default"] {
            let arch = variant(name).expect("variant");
            let net = BatchNet::new(&arch, Role::Actor, &mut lcg(11)).expect("net");
            let bytes = init::to_safetensors(&net.export()).expect("bytes");
            let manifest = init::manifest_for(arch, "w.safetensors", "test");
            let loaded = from_parts(manifest, &bytes, std::path::Path::new("(test)"))
                .expect("the loader takes it");
            let Network::SarActor(mut flying) = loaded.network else {
                panic!("a sar_actor");
            };
            let n = 5;
            let x = rows(n);
            let mut tape = Tape::default();
            let batched = net.forward(&x, None, &mut tape).to_vec();
            let (d, l) = (DEPTH_W * DEPTH_H, SCAN_SECTORS);
            for (r, row) in x.chunks_exact(INPUT_LEN).enumerate() {
                let a = flying.forward(&row[..d], &row[d..d + l], &row[d + l..]);
                for k in 0..3 {
                    let diff = (a[k] - batched[r * 3 + k]).abs();
                    assert!(diff < 1e-5, "{name} row {r} output {k}: {diff}");
                }
            }
            assert!((batched[0] - batched[3]).abs() > 1e-4, "outputs vary");
        }
    }

    /// The same for the MLP, whose hidden and head activations are all tanh.
    #[test]
    fn batched_mlp_matches_the_flying_one() {
        use crate::net::{from_parts, init, Network};
        let arch = variant("mlp37").expect("mlp37");
        let net = BatchNet::new(&arch, Role::Actor, &mut lcg(11)).expect("net");
        assert_eq!(net.row_len(), 37);
        let bytes = init::to_safetensors(&net.export()).expect("bytes");
        let manifest = init::manifest_for(arch, "w.safetensors", "test");
        let loaded = from_parts(manifest, &bytes, std::path::Path::new("(test)"))
            .expect("the loader takes it");
        let Network::Mlp(mut flying) = loaded.network else {
            panic!("an mlp");
        };
        let n = 5;
        let x = rows_of(n, 37);
        let mut tape = Tape::default();
        let batched = net.forward(&x, None, &mut tape).to_vec();
        for (r, row) in x.chunks_exact(37).enumerate() {
            let mut a = [0.0; 3];
            flying.forward(row, &mut a);
            for k in 0..3 {
                let diff = (a[k] - batched[r * 3 + k]).abs();
                assert!(diff < 1e-5, "row {r} output {k}: {diff}");
            }
        }
        assert!((batched[0] - batched[3]).abs() > 1e-4, "outputs vary");
    }

    #[test]
    fn refuses_what_it_cannot_train() {
        // The paper's 64 x 48 depth image is not what the observation builder makes.
        let paper = variant("paper").expect("paper");
        assert!(BatchNet::new(&paper, Role::Actor, &mut lcg(1)).is_err());
        let narrow = Architecture::Mlp {
            input: 37,
            hidden: vec![64, 0],
            output: 3,
        };
        assert!(BatchNet::new(&narrow, Role::Actor, &mut lcg(1)).is_err());
    }

    #[test]
    fn import_checks_every_tensor() {
        let arch = variant("dense").expect("dense");
        let a = BatchNet::new(&arch, Role::Actor, &mut lcg(1)).expect("net");
        let mut b = BatchNet::new(&arch, Role::Actor, &mut lcg(2)).expect("net");
        let tensors = a.export();
        let get = |k: &str| {
            tensors
                .iter()
                .find(|(n, _, _)| format!("x.{n}") == k)
                .map(|t| t.2.clone())
        };
        b.import("x.", &get).expect("import");
        assert_eq!(a.params, b.params);
        let short = |k: &str| {
            get(k).map(|mut v| {
                v.pop();
                v
            })
        };
        let before = b.params.clone();
        let e = b.import("x.", &short).expect_err("short tensor");
        assert!(e.to_string().contains("x.depth.fc0.weight"), "{e}");
        assert_eq!(b.params, before, "nothing changed");
    }
}
