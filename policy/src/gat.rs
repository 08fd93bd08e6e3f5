//! The graph-attention task allocator's network (REFERENCE.md section 7): embedded inference and
//! the training passes, one forward for both.
//!
//! - Every node of a decision (each live vehicle, each open task) has a feature row (built by
//!   `team::gat`). A linear layer, batch norm and LeakyReLU embed it.
//! - Graph-attention layers, several heads each, concatenated, mix the embeddings over the
//!   complete graph of the decision's nodes.
//! - For each deciding vehicle an MLP scores every open task and staying idle; a softmax over
//!   those `M + 1` choices is its decision.
//!
//! Departures from the plain GAT layer, and why: the attention logit of each head gets a learned
//! multiple of the path distance between the two nodes, and the pair MLP gets features of the
//! pair (the builder's: path distance, how much sooner another vehicle could be there, ...).
//! Rooms near in metres can be far apart by path; coordinates alone would hide that.
//!
//! Batch norm follows PyTorch: in training the statistics of the batch (all nodes of all graphs
//! of the batch), with running averages kept for inference.
//!
//! Tensor names: `embed.{weight,bias}`, `embed.bn.{weight,bias,running_mean,running_var}`,
//! `gat{l}.{weight,att_src,att_dst,dist,bias}`, `head.vehicle.weight`, `head.task.weight`,
//! `head.pair` (pair features), `head.{bias,idle}`, `head.out.{weight,bias}`.

use crate::net::batch::{gemm, Mat, MatMut};
use crate::net::manifest::Provenance;
use crate::net::{manifest_err, read_manifest, LoadError, Tensors};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The manifest's `format`.
pub const GAT_FORMAT: &str = "sar-gat-allocator";
/// Manifest format version this code reads.
pub const GAT_VERSION: u32 = 1;
/// Largest width of any layer a manifest may ask for.
const MAX_WIDTH: usize = 4096;
/// Most graph-attention layers a manifest may ask for.
const MAX_LAYERS: usize = 16;
/// Most trained parameters a manifest may ask for (the bundled network has 19 k).
const MAX_PARAMS: usize = 16 << 20;

/// Layer sizes of the allocator network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatArch {
    /// Features per node.
    pub features: usize,
    /// Width of the embedding (linear + batch norm + LeakyReLU).
    pub embed: usize,
    /// Attention heads per layer.
    pub heads: usize,
    /// Width of each head; a layer's output is `heads * head_dim` wide.
    pub head_dim: usize,
    /// Graph-attention layers.
    pub layers: usize,
    /// Hidden width of the pair MLP that scores a (vehicle, choice) pair.
    pub pair_hidden: usize,
    /// Features of each (decider, task) pair fed to the pair MLP (`GraphInput::pair`).
    pub pair_features: usize,
    /// LeakyReLU negative slope (everywhere, attention logits included).
    pub leaky_relu_slope: f32,
    /// Batch-norm epsilon.
    pub bn_eps: f32,
}

impl GatArch {
    /// The SAR paper's sizes (linear 64, two layers of 5 heads) over `features` features
    /// (one pair feature; set `pair_features` for more).
    pub fn paper(features: usize) -> Self {
        Self {
            features,
            embed: 64,
            heads: 5,
            head_dim: 16,
            layers: 2,
            pair_hidden: 32,
            pair_features: 1,
            leaky_relu_slope: 0.2,
            bn_eps: 1e-5,
        }
    }

    fn check(&self) -> Result<(), String> {
        let widths = [
            self.features,
            self.embed,
            self.heads,
            self.head_dim,
            self.layers,
            self.pair_hidden,
            self.pair_features,
        ];
        if widths.iter().any(|&w| w == 0 || w > MAX_WIDTH) || self.heads * self.head_dim > MAX_WIDTH
        {
            return Err(format!("every width must be in 1..={MAX_WIDTH}"));
        }
        if self.layers > MAX_LAYERS {
            return Err(format!("at most {MAX_LAYERS} graph-attention layers"));
        }
        // Before anything is allocated for it: a manifest must not be able to ask for more
        // memory than the machine has.
        let params = specs(self)
            .iter()
            .map(|(_, shape)| shape.iter().product::<usize>())
            .sum::<usize>();
        if params > MAX_PARAMS {
            return Err(format!(
                "{params} parameters; at most {MAX_PARAMS} are accepted"
            ));
        }
        if !(0.0..1.0).contains(&self.leaky_relu_slope) {
            return Err("leaky_relu_slope must be in [0, 1)".into());
        }
        if !(self.bn_eps.is_finite() && self.bn_eps > 0.0) {
            return Err("bn_eps must be positive".into());
        }
        Ok(())
    }

    fn width(&self) -> usize {
        self.heads * self.head_dim
    }
}

/// The allocator network and what it was trained on, beside a safetensors file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GatManifest {
    /// Always [`GAT_FORMAT`].
    pub format: String,
    /// Must be [`GAT_VERSION`].
    pub version: u32,
    /// Weights file, relative to the manifest.
    pub weights: String,
    /// Layer sizes.
    pub architecture: GatArch,
    /// Version of the node features the network was trained on (`team::gat::FEATURE_VERSION`).
    pub feature_version: u32,
    /// Where the weights come from.
    pub provenance: Provenance,
}

/// Why an input could not be scored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum GatError {
    /// The graph's arrays do not agree with each other or with the network.
    #[error("allocator input: {0}")]
    Input(String),
}

/// One decision as the network sees it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GraphInput {
    /// Number of nodes.
    pub nodes: usize,
    /// `nodes x features`, row-major.
    pub features: Vec<f32>,
    /// `nodes x nodes` path distances (normalised by the builder).
    pub dist: Vec<f32>,
    /// Node rows of the deciding vehicles.
    pub deciders: Vec<usize>,
    /// Node rows of the open tasks, in choice order; choice `tasks.len()` is "idle".
    pub tasks: Vec<usize>,
    /// `deciders x tasks x pair_features`: what the builder says about each pair.
    pub pair: Vec<f32>,
}

impl GraphInput {
    /// Choices per decider: every open task, then idle.
    pub fn choices(&self) -> usize {
        self.tasks.len() + 1
    }

    fn check(&self, features: usize, pair_features: usize) -> Result<(), GatError> {
        let n = self.nodes;
        let bad = |m: String| Err(GatError::Input(m));
        if n == 0 {
            return bad("no nodes".into());
        }
        if self.features.len() != n * features {
            return bad(format!(
                "{} feature values for {n} nodes of {features}",
                self.features.len()
            ));
        }
        if self.dist.len() != n * n {
            return bad(format!("{} distances for {n} nodes", self.dist.len()));
        }
        if self.pair.len() != self.deciders.len() * self.tasks.len() * pair_features {
            return bad(format!(
                "{} pair values for {} deciders, {} tasks, {pair_features} per pair",
                self.pair.len(),
                self.deciders.len(),
                self.tasks.len()
            ));
        }
        if self.deciders.iter().chain(&self.tasks).any(|&r| r >= n) {
            return bad("a decider or task row is past the last node".into());
        }
        if self
            .features
            .iter()
            .chain(&self.dist)
            .chain(&self.pair)
            .any(|x| !x.is_finite())
        {
            return bad("a feature or distance is not finite".into());
        }
        Ok(())
    }
}

/// Batch-norm statistics: the batch's (training) or the running averages (inference).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Batch statistics; gradients can flow.
    Train,
    /// Running averages.
    Eval,
}

#[derive(Debug, Clone)]
struct LayerAt {
    d_in: usize,
    w: usize,
    a_src: usize,
    a_dst: usize,
    dist: usize,
    bias: usize,
}

/// Offsets of every parameter tensor in the flat vector.
#[derive(Debug, Clone)]
struct At {
    embed_w: usize,
    embed_b: usize,
    bn_w: usize,
    bn_b: usize,
    layers: Vec<LayerAt>,
    hv: usize,
    ht: usize,
    hd: usize,
    hb: usize,
    hidle: usize,
    ow: usize,
    ob: usize,
}

/// Names and shapes of the trained parameters, in the flat vector's order.
fn specs(a: &GatArch) -> Vec<(String, Vec<usize>)> {
    let w = a.width();
    let mut v = vec![
        ("embed.weight".to_string(), vec![a.embed, a.features]),
        ("embed.bias".into(), vec![a.embed]),
        ("embed.bn.weight".into(), vec![a.embed]),
        ("embed.bn.bias".into(), vec![a.embed]),
    ];
    for l in 0..a.layers {
        let d_in = if l == 0 { a.embed } else { w };
        v.push((format!("gat{l}.weight"), vec![w, d_in]));
        v.push((format!("gat{l}.att_src"), vec![a.heads, a.head_dim]));
        v.push((format!("gat{l}.att_dst"), vec![a.heads, a.head_dim]));
        v.push((format!("gat{l}.dist"), vec![a.heads]));
        v.push((format!("gat{l}.bias"), vec![w]));
    }
    let p = a.pair_hidden;
    v.push(("head.vehicle.weight".into(), vec![p, w]));
    v.push(("head.task.weight".into(), vec![p, w]));
    v.push(("head.pair".into(), vec![p, a.pair_features]));
    v.push(("head.bias".into(), vec![p]));
    v.push(("head.idle".into(), vec![p]));
    v.push(("head.out.weight".into(), vec![1, p]));
    v.push(("head.out.bias".into(), vec![1]));
    v
}

impl At {
    fn new(a: &GatArch) -> (Self, usize) {
        let specs = specs(a);
        let mut off = Vec::with_capacity(specs.len());
        let mut n = 0;
        for (_, s) in &specs {
            off.push(n);
            n += s.iter().product::<usize>();
        }
        let layers = (0..a.layers)
            .map(|l| LayerAt {
                d_in: if l == 0 { a.embed } else { a.width() },
                w: off[4 + 5 * l],
                a_src: off[5 + 5 * l],
                a_dst: off[6 + 5 * l],
                dist: off[7 + 5 * l],
                bias: off[8 + 5 * l],
            })
            .collect();
        let h = 4 + 5 * a.layers;
        (
            Self {
                embed_w: off[0],
                embed_b: off[1],
                bn_w: off[2],
                bn_b: off[3],
                layers,
                hv: off[h],
                ht: off[h + 1],
                hd: off[h + 2],
                hb: off[h + 3],
                hidle: off[h + 4],
                ow: off[h + 5],
                ob: off[h + 6],
            },
            n,
        )
    }
}

/// Everything a forward pass keeps for its backward pass (and its outputs). Reused across
/// calls: buffers only grow.
#[derive(Debug, Clone, Default)]
pub struct GatTape {
    /// First node row of each graph in the stacked arrays (and the total at the end).
    node_off: Vec<usize>,
    /// Start of each graph's attention block (`n_g^2 * heads` values each).
    att_off: Vec<usize>,
    /// Start of each graph's deciders in the decider-major arrays.
    dec_off: Vec<usize>,
    /// Start of each graph's logits.
    logit_off: Vec<usize>,
    x: Vec<f32>,
    zhat: Vec<f32>,
    pre0: Vec<f32>,
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    /// `h[0]` the embedding, `h[l + 1]` layer `l`'s output.
    h: Vec<Vec<f32>>,
    g: Vec<Vec<f32>>,
    s: Vec<Vec<f32>>,
    t: Vec<Vec<f32>>,
    alpha: Vec<Vec<f32>>,
    agg: Vec<Vec<f32>>,
    /// Per decider: `P_v h_v + b`.
    hv: Vec<f32>,
    /// Per node: `P_t h_t`.
    ht: Vec<f32>,
    /// Per (decider, choice): the pair MLP's pre-activation.
    u_pre: Vec<f32>,
    logits: Vec<f32>,
}

impl GatTape {
    /// Logits of graph `k` of the last forward: `deciders x choices`, decider-major.
    pub fn logits(&self, k: usize) -> &[f32] {
        match (self.logit_off.get(k), self.logit_off.get(k + 1)) {
            (Some(&a), Some(&b)) => &self.logits[a..b],
            _ => &[],
        }
    }

    /// Every logit of the last forward, graph after graph.
    pub fn all_logits(&self) -> &[f32] {
        &self.logits
    }
}

/// Resizes without shrinking capacity; contents are overwritten by the caller.
fn fit(v: &mut Vec<f32>, n: usize) {
    v.clear();
    v.resize(n, 0.0);
}

fn leaky(x: f32, slope: f32) -> f32 {
    if x >= 0.0 {
        x
    } else {
        slope * x
    }
}

fn leaky_grad(x: f32, slope: f32) -> f32 {
    if x >= 0.0 {
        1.0
    } else {
        slope
    }
}

/// `y (n x out) = x (n x inp) W^T (+ beta y)`, with `W` stored `out x inp` (PyTorch's layout).
fn xwt(x: &[f32], n: usize, inp: usize, w: &[f32], out: usize, beta: f32, y: &mut [f32]) {
    gemm(
        n,
        inp,
        out,
        Mat::new(x, inp, 1),
        Mat::new(w, 1, inp),
        beta,
        MatMut::new(y, out, 1),
    );
}

/// `dW (out x inp) += dy^T (out x n) x (n x inp)`.
fn acc_dw(dy: &[f32], n: usize, out: usize, x: &[f32], inp: usize, dw: &mut [f32]) {
    gemm(
        out,
        n,
        inp,
        Mat::new(dy, 1, out),
        Mat::new(x, inp, 1),
        1.0,
        MatMut::new(dw, inp, 1),
    );
}

/// `dx (n x inp) (+)= dy (n x out) W (out x inp)`.
fn dy_w(dy: &[f32], n: usize, out: usize, w: &[f32], inp: usize, beta: f32, dx: &mut [f32]) {
    gemm(
        n,
        out,
        inp,
        Mat::new(dy, out, 1),
        Mat::new(w, inp, 1),
        beta,
        MatMut::new(dx, inp, 1),
    );
}

/// The allocator network: flat parameters and batch-norm running statistics.
#[derive(Debug, Clone)]
pub struct GatNet {
    arch: GatArch,
    at: At,
    /// Trained parameters, in [`GatNet::names`] order.
    pub params: Vec<f32>,
    /// Batch-norm running mean (inference).
    pub running_mean: Vec<f32>,
    /// Batch-norm running variance (inference).
    pub running_var: Vec<f32>,
}

impl GatNet {
    /// A freshly initialised network (PyTorch-like fan-in uniform weights, batch norm at the
    /// identity, no distance bias).
    ///
    /// # Errors
    /// [`LoadError::Architecture`] for sizes out of range.
    pub fn new(arch: GatArch, seed: u64) -> Result<Self, LoadError> {
        arch.check().map_err(LoadError::Architecture)?;
        let (at, n) = At::new(&arch);
        let mut next = crate::net::init::uniform(seed);
        let mut params = Vec::with_capacity(n);
        for (name, shape) in specs(&arch) {
            let count: usize = shape.iter().product();
            let fan_in = shape.get(1).copied().unwrap_or(arch.head_dim).max(1);
            let scale = (1.0 / fan_in as f32).sqrt();
            for _ in 0..count {
                let r = next();
                params.push(if name == "embed.bn.weight" {
                    1.0
                } else if name.ends_with(".dist") || name == "embed.bn.bias" {
                    0.0
                } else {
                    scale * r
                });
            }
        }
        Ok(Self {
            running_mean: vec![0.0; arch.embed],
            running_var: vec![1.0; arch.embed],
            arch,
            at,
            params,
        })
    }

    /// Layer sizes.
    pub fn arch(&self) -> &GatArch {
        &self.arch
    }

    /// Names and shapes of the trained parameters.
    pub fn names(&self) -> Vec<(String, Vec<usize>)> {
        specs(&self.arch)
    }

    /// Every tensor (trained parameters and batch-norm statistics), for safetensors.
    pub fn export(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        let mut off = 0;
        let mut v: Vec<(String, Vec<usize>, Vec<f32>)> = specs(&self.arch)
            .into_iter()
            .map(|(name, shape)| {
                let n: usize = shape.iter().product();
                let data = self.params[off..off + n].to_vec();
                off += n;
                (name, shape, data)
            })
            .collect();
        let e = self.arch.embed;
        v.push((
            "embed.bn.running_mean".into(),
            vec![e],
            self.running_mean.clone(),
        ));
        v.push((
            "embed.bn.running_var".into(),
            vec![e],
            self.running_var.clone(),
        ));
        v
    }

    /// The network of `arch` from safetensors bytes; every tensor's presence, shape, dtype and
    /// finiteness is checked, and the running variance must be positive.
    ///
    /// # Errors
    /// [`LoadError`] naming the tensor at fault.
    pub fn from_safetensors(arch: GatArch, bytes: &[u8]) -> Result<Self, LoadError> {
        arch.check().map_err(LoadError::Architecture)?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| LoadError::Weights(e.to_string()))?;
        let t = Tensors { st };
        let (at, n) = At::new(&arch);
        let mut params = Vec::with_capacity(n);
        for (name, shape) in specs(&arch) {
            params.extend(t.get(&name, &shape)?);
        }
        let e = arch.embed;
        let running_mean = t.get("embed.bn.running_mean", &[e])?;
        let running_var = t.get("embed.bn.running_var", &[e])?;
        if running_var.iter().any(|v| *v < 0.0) {
            return Err(LoadError::Architecture(
                "embed.bn.running_var holds a negative variance".into(),
            ));
        }
        Ok(Self {
            arch,
            at,
            params,
            running_mean,
            running_var,
        })
    }

    /// Number of trained parameters.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// True when the network has no parameters (never, for a valid architecture).
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Forward pass over `graphs` (one batch; batch norm pools all their nodes in
    /// [`Mode::Train`]). Logits land in `tape` ([`GatTape::logits`]).
    ///
    /// # Errors
    /// [`GatError::Input`] when a graph is malformed; the tape is then not valid.
    pub fn forward(
        &self,
        graphs: &[&GraphInput],
        mode: Mode,
        tape: &mut GatTape,
    ) -> Result<(), GatError> {
        let a = &self.arch;
        let (f, e, kh, fd, w) = (a.features, a.embed, a.heads, a.head_dim, a.width());
        let slope = a.leaky_relu_slope;
        let q = a.pair_features;
        for g in graphs {
            g.check(f, q)?;
        }
        tape.node_off.clear();
        tape.att_off.clear();
        tape.dec_off.clear();
        tape.logit_off.clear();
        let (mut nodes, mut att, mut dec, mut logit) = (0, 0, 0, 0);
        for g in graphs {
            tape.node_off.push(nodes);
            tape.att_off.push(att);
            tape.dec_off.push(dec);
            tape.logit_off.push(logit);
            nodes += g.nodes;
            att += g.nodes * g.nodes * kh;
            dec += g.deciders.len();
            logit += g.deciders.len() * g.choices();
        }
        tape.node_off.push(nodes);
        tape.att_off.push(att);
        tape.dec_off.push(dec);
        tape.logit_off.push(logit);
        let n = nodes;
        if n == 0 {
            return Err(GatError::Input("an empty batch".into()));
        }
        let p = &self.params;
        let at = &self.at;

        // Embedding: linear, batch norm, LeakyReLU.
        fit(&mut tape.x, n * f);
        for (k, g) in graphs.iter().enumerate() {
            let o = tape.node_off[k] * f;
            tape.x[o..o + g.nodes * f].copy_from_slice(&g.features);
        }
        fit(&mut tape.zhat, n * e);
        for r in 0..n {
            tape.zhat[r * e..(r + 1) * e].copy_from_slice(&p[at.embed_b..at.embed_b + e]);
        }
        xwt(&tape.x, n, f, &p[at.embed_w..], e, 1.0, &mut tape.zhat);
        fit(&mut tape.mean, e);
        fit(&mut tape.inv_std, e);
        match mode {
            Mode::Train => {
                for c in 0..e {
                    let mu = (0..n).map(|r| tape.zhat[r * e + c]).sum::<f32>() / n as f32;
                    let var = (0..n)
                        .map(|r| (tape.zhat[r * e + c] - mu).powi(2))
                        .sum::<f32>()
                        / n as f32;
                    tape.mean[c] = mu;
                    tape.inv_std[c] = 1.0 / (var + a.bn_eps).sqrt();
                }
            }
            Mode::Eval => {
                for c in 0..e {
                    tape.mean[c] = self.running_mean[c];
                    tape.inv_std[c] = 1.0 / (self.running_var[c] + a.bn_eps).sqrt();
                }
            }
        }
        fit(&mut tape.pre0, n * e);
        for r in 0..n {
            for c in 0..e {
                let i = r * e + c;
                let zh = (tape.zhat[i] - tape.mean[c]) * tape.inv_std[c];
                tape.zhat[i] = zh;
                tape.pre0[i] = p[at.bn_w + c] * zh + p[at.bn_b + c];
            }
        }
        let layers = a.layers;
        tape.h.resize_with(layers + 1, Vec::new);
        tape.g.resize_with(layers, Vec::new);
        tape.s.resize_with(layers, Vec::new);
        tape.t.resize_with(layers, Vec::new);
        tape.alpha.resize_with(layers, Vec::new);
        tape.agg.resize_with(layers, Vec::new);
        fit(&mut tape.h[0], n * e);
        for (h, &x) in tape.h[0].iter_mut().zip(&tape.pre0) {
            *h = leaky(x, slope);
        }

        // Graph attention.
        for (l, la) in at.layers.iter().enumerate() {
            let d_in = la.d_in;
            let (h_in, h_rest) = tape.h.split_at_mut(l + 1);
            let h_in = &h_in[l];
            let gl = &mut tape.g[l];
            fit(gl, n * w);
            xwt(h_in, n, d_in, &p[la.w..], w, 0.0, gl);
            let (sl, tl) = (&mut tape.s[l], &mut tape.t[l]);
            fit(sl, n * kh);
            fit(tl, n * kh);
            for r in 0..n {
                for k in 0..kh {
                    let gk = &gl[r * w + k * fd..r * w + (k + 1) * fd];
                    let asrc = &p[la.a_src + k * fd..la.a_src + (k + 1) * fd];
                    let adst = &p[la.a_dst + k * fd..la.a_dst + (k + 1) * fd];
                    sl[r * kh + k] = gk.iter().zip(asrc).map(|(x, y)| x * y).sum();
                    tl[r * kh + k] = gk.iter().zip(adst).map(|(x, y)| x * y).sum();
                }
            }
            let al = &mut tape.alpha[l];
            fit(al, att);
            let agg = &mut tape.agg[l];
            fit(agg, n * w);
            for r in 0..n {
                agg[r * w..(r + 1) * w].copy_from_slice(&p[la.bias..la.bias + w]);
            }
            for (gi, g) in graphs.iter().enumerate() {
                let (no, ao, ng) = (tape.node_off[gi], tape.att_off[gi], g.nodes);
                for k in 0..kh {
                    let c = p[la.dist + k];
                    for i in 0..ng {
                        let row = &mut al[ao + (k * ng + i) * ng..ao + (k * ng + i + 1) * ng];
                        let si = sl[(no + i) * kh + k];
                        let mut mx = f32::NEG_INFINITY;
                        for (j, v) in row.iter_mut().enumerate() {
                            *v = leaky(si + tl[(no + j) * kh + k], slope) + c * g.dist[i * ng + j];
                            mx = mx.max(*v);
                        }
                        let mut sum = 0.0;
                        for v in row.iter_mut() {
                            *v = (*v - mx).exp();
                            sum += *v;
                        }
                        for v in row.iter_mut() {
                            *v /= sum;
                        }
                    }
                    // agg_i[k] += sum_j alpha_ij g_j[k]: one strided GEMM per head and graph.
                    gemm(
                        ng,
                        ng,
                        fd,
                        Mat::new(&al[ao + k * ng * ng..ao + (k + 1) * ng * ng], ng, 1),
                        Mat::new(&gl[no * w + k * fd..], w, 1),
                        1.0,
                        MatMut::new(&mut agg[no * w + k * fd..], w, 1),
                    );
                }
            }
            let h_out = &mut h_rest[0];
            fit(h_out, n * w);
            for (h, &x) in h_out.iter_mut().zip(agg.iter()) {
                *h = leaky(x, slope);
            }
        }

        // Pair MLP per (decider, choice).
        let hid = a.pair_hidden;
        let hl = &tape.h[layers];
        fit(&mut tape.ht, n * hid);
        xwt(hl, n, w, &p[at.ht..], hid, 0.0, &mut tape.ht);
        fit(&mut tape.hv, dec * hid);
        fit(&mut tape.u_pre, logit * hid);
        fit(&mut tape.logits, logit);
        for (gi, g) in graphs.iter().enumerate() {
            let no = tape.node_off[gi];
            for (di, &dr) in g.deciders.iter().enumerate() {
                let d = tape.dec_off[gi] + di;
                let hv = &mut tape.hv[d * hid..(d + 1) * hid];
                hv.copy_from_slice(&p[at.hb..at.hb + hid]);
                xwt(
                    &hl[(no + dr) * w..(no + dr + 1) * w],
                    1,
                    w,
                    &p[at.hv..],
                    hid,
                    1.0,
                    hv,
                );
                for c in 0..g.choices() {
                    let li = tape.logit_off[gi] + di * g.choices() + c;
                    let u = &mut tape.u_pre[li * hid..(li + 1) * hid];
                    if let Some(&tr) = g.tasks.get(c) {
                        let pf = &g.pair[(di * g.tasks.len() + c) * q..][..q];
                        let ht = &tape.ht[(no + tr) * hid..(no + tr + 1) * hid];
                        for j in 0..hid {
                            let wp = &p[at.hd + j * q..at.hd + (j + 1) * q];
                            u[j] =
                                hv[j] + ht[j] + wp.iter().zip(pf).map(|(w, x)| w * x).sum::<f32>();
                        }
                    } else {
                        for j in 0..hid {
                            u[j] = hv[j] + p[at.hidle + j];
                        }
                    }
                    tape.logits[li] = p[at.ob]
                        + u.iter()
                            .zip(&p[at.ow..at.ow + hid])
                            .map(|(&x, &wo)| leaky(x, slope) * wo)
                            .sum::<f32>();
                }
            }
        }
        Ok(())
    }

    /// Gradients of a loss with `dlogits` (the loss's gradient for [`GatTape::all_logits`])
    /// added to `grads` (one per parameter), through the forward recorded in `tape` for the
    /// same `graphs`. In [`Mode::Train`] batch norm's statistics are differentiated too.
    pub fn backward(
        &self,
        graphs: &[&GraphInput],
        mode: Mode,
        tape: &GatTape,
        dlogits: &[f32],
        grads: &mut [f32],
    ) {
        let a = &self.arch;
        let (f, e, kh, fd, w, hid) = (
            a.features,
            a.embed,
            a.heads,
            a.head_dim,
            a.width(),
            a.pair_hidden,
        );
        let npf = a.pair_features;
        let slope = a.leaky_relu_slope;
        let p = &self.params;
        let at = &self.at;
        let n = tape.node_off.last().copied().unwrap_or(0);
        let layers = a.layers;
        let hl = &tape.h[layers];

        // Pair MLP.
        let mut dh = vec![0.0f32; n * w];
        let mut dht = vec![0.0f32; n * hid];
        let mut dhv = vec![0.0f32; hid];
        for (gi, g) in graphs.iter().enumerate() {
            let no = tape.node_off[gi];
            for (di, &dr) in g.deciders.iter().enumerate() {
                dhv.fill(0.0);
                for c in 0..g.choices() {
                    let li = tape.logit_off[gi] + di * g.choices() + c;
                    let dl = dlogits[li];
                    if dl == 0.0 {
                        continue;
                    }
                    let u = &tape.u_pre[li * hid..(li + 1) * hid];
                    grads[at.ob] += dl;
                    for q in 0..hid {
                        grads[at.ow + q] += dl * leaky(u[q], slope);
                        let du = dl * p[at.ow + q] * leaky_grad(u[q], slope);
                        dhv[q] += du;
                        if let Some(&tr) = g.tasks.get(c) {
                            dht[(no + tr) * hid + q] += du;
                            let pf = &g.pair[(di * g.tasks.len() + c) * npf..][..npf];
                            for (gw, x) in grads[at.hd + q * npf..][..npf].iter_mut().zip(pf) {
                                *gw += du * x;
                            }
                        } else {
                            grads[at.hidle + q] += du;
                        }
                    }
                }
                for q in 0..hid {
                    grads[at.hb + q] += dhv[q];
                }
                let row = (no + dr) * w..(no + dr + 1) * w;
                acc_dw(&dhv, 1, hid, &hl[row.clone()], w, &mut grads[at.hv..]);
                dy_w(&dhv, 1, hid, &p[at.hv..], w, 1.0, &mut dh[row]);
            }
        }
        acc_dw(&dht, n, hid, hl, w, &mut grads[at.ht..]);
        dy_w(&dht, n, hid, &p[at.ht..], w, 1.0, &mut dh);

        // Graph attention, last layer first.
        for (l, la) in at.layers.iter().enumerate().rev() {
            let d_in = la.d_in;
            let (gl, al, agg) = (&tape.g[l], &tape.alpha[l], &tape.agg[l]);
            let (sl, tl) = (&tape.s[l], &tape.t[l]);
            // Through the activation, then the bias.
            let mut dagg = dh;
            for (d, &x) in dagg.iter_mut().zip(agg) {
                *d *= leaky_grad(x, slope);
            }
            for r in 0..n {
                for c in 0..w {
                    grads[la.bias + c] += dagg[r * w + c];
                }
            }
            let mut dg = vec![0.0f32; n * w];
            let mut ds = vec![0.0f32; n * kh];
            let mut dt = vec![0.0f32; n * kh];
            for (gi, g) in graphs.iter().enumerate() {
                let (no, ao, ng) = (tape.node_off[gi], tape.att_off[gi], g.nodes);
                let mut dalpha = vec![0.0f32; ng * ng];
                for k in 0..kh {
                    let ak = &al[ao + k * ng * ng..ao + (k + 1) * ng * ng];
                    // dg_j += sum_i alpha_ij dagg_i
                    gemm(
                        ng,
                        ng,
                        fd,
                        Mat::new(ak, 1, ng),
                        Mat::new(&dagg[no * w + k * fd..], w, 1),
                        1.0,
                        MatMut::new(&mut dg[no * w + k * fd..], w, 1),
                    );
                    // dalpha_ij = dagg_i . g_j
                    gemm(
                        ng,
                        fd,
                        ng,
                        Mat::new(&dagg[no * w + k * fd..], w, 1),
                        Mat::new(&gl[no * w + k * fd..], 1, w),
                        0.0,
                        MatMut::new(&mut dalpha, ng, 1),
                    );
                    for i in 0..ng {
                        let arow = &ak[i * ng..(i + 1) * ng];
                        let drow = &dalpha[i * ng..(i + 1) * ng];
                        let dot: f32 = arow.iter().zip(drow).map(|(x, y)| x * y).sum();
                        let si = sl[(no + i) * kh + k];
                        for j in 0..ng {
                            let de = arow[j] * (drow[j] - dot);
                            grads[la.dist + k] += de * g.dist[i * ng + j];
                            let pre = si + tl[(no + j) * kh + k];
                            let dpre = de * leaky_grad(pre, slope);
                            ds[(no + i) * kh + k] += dpre;
                            dt[(no + j) * kh + k] += dpre;
                        }
                    }
                }
            }
            for r in 0..n {
                for k in 0..kh {
                    let (dsr, dtr) = (ds[r * kh + k], dt[r * kh + k]);
                    for q in 0..fd {
                        let gi = r * w + k * fd + q;
                        grads[la.a_src + k * fd + q] += dsr * gl[gi];
                        grads[la.a_dst + k * fd + q] += dtr * gl[gi];
                        dg[gi] += dsr * p[la.a_src + k * fd + q] + dtr * p[la.a_dst + k * fd + q];
                    }
                }
            }
            let h_in = &tape.h[l];
            acc_dw(&dg, n, w, h_in, d_in, &mut grads[la.w..]);
            let mut dh_in = vec![0.0f32; n * d_in];
            dy_w(&dg, n, w, &p[la.w..], d_in, 0.0, &mut dh_in);
            dh = dh_in;
        }

        // Embedding: LeakyReLU, batch norm, linear.
        let mut dz = vec![0.0f32; n * e];
        for c in 0..e {
            let gamma = p[at.bn_w + c];
            let mut sum_dzh = 0.0;
            let mut sum_dzh_zh = 0.0;
            for r in 0..n {
                let i = r * e + c;
                let dpre = dh[i] * leaky_grad(tape.pre0[i], slope);
                grads[at.bn_w + c] += dpre * tape.zhat[i];
                grads[at.bn_b + c] += dpre;
                let dzh = dpre * gamma;
                dz[i] = dzh;
                sum_dzh += dzh;
                sum_dzh_zh += dzh * tape.zhat[i];
            }
            let inv = tape.inv_std[c];
            for r in 0..n {
                let i = r * e + c;
                dz[i] = match mode {
                    Mode::Train => {
                        inv * (dz[i] - sum_dzh / n as f32 - tape.zhat[i] * sum_dzh_zh / n as f32)
                    }
                    Mode::Eval => inv * dz[i],
                };
            }
        }
        for r in 0..n {
            for c in 0..e {
                grads[at.embed_b + c] += dz[r * e + c];
            }
        }
        acc_dw(&dz, n, e, &tape.x, f, &mut grads[at.embed_w..]);
    }

    /// Folds the last [`Mode::Train`] forward's batch statistics into the running averages
    /// (`momentum` is the new batch's weight, PyTorch's 0.1; unbiased variance).
    pub fn update_running(&mut self, tape: &GatTape, momentum: f32) {
        let n = tape.node_off.last().copied().unwrap_or(0);
        if n < 2 {
            return;
        }
        let eps = self.arch.bn_eps;
        for c in 0..self.arch.embed {
            let var = 1.0 / (tape.inv_std[c] * tape.inv_std[c]) - eps;
            let unbiased = var * n as f32 / (n - 1) as f32;
            self.running_mean[c] =
                (1.0 - momentum) * self.running_mean[c] + momentum * tape.mean[c];
            self.running_var[c] = (1.0 - momentum) * self.running_var[c] + momentum * unbiased;
        }
    }
}

/// Softmax cross-entropy of each decider's logits against its label (a choice index); the
/// mean over labelled deciders is returned and its gradient written to `dlogits`.
/// `labels[d]` is `None` for a decider without a label (its gradient is zero).
pub fn cross_entropy(
    logits: &[f32],
    choices: &[usize],
    labels: &[Option<usize>],
    dlogits: &mut [f32],
) -> f32 {
    let count = labels.iter().flatten().count().max(1) as f32;
    let mut loss = 0.0;
    let mut o = 0;
    dlogits.fill(0.0);
    for (&m, label) in choices.iter().zip(labels) {
        let row = &logits[o..o + m];
        if let Some(y) = *label {
            let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let z: f32 = row.iter().map(|x| (x - mx).exp()).sum();
            loss += (z.ln() + mx - row[y]) / count;
            for (c, d) in dlogits[o..o + m].iter_mut().enumerate() {
                let pc = (row[c] - mx).exp() / z;
                *d = (pc - f32::from(c == y)) / count;
            }
        }
        o += m;
    }
    loss
}

/// A loaded allocator network and its manifest.
#[derive(Debug, Clone)]
pub struct LoadedGat {
    /// The manifest.
    pub manifest: GatManifest,
    /// The network.
    pub net: GatNet,
}

/// Builds the allocator from a manifest and safetensors bytes.
///
/// # Errors
/// [`LoadError`] for any inconsistency (format, version, sizes, tensors).
pub fn from_parts(
    manifest: GatManifest,
    weights: &[u8],
    path: &Path,
) -> Result<LoadedGat, LoadError> {
    if manifest.format != GAT_FORMAT {
        return Err(manifest_err(
            path,
            format!("format `{}` is not \"{GAT_FORMAT}\"", manifest.format),
        ));
    }
    if manifest.version != GAT_VERSION {
        return Err(LoadError::Version {
            found: manifest.version,
        });
    }
    let net = GatNet::from_safetensors(manifest.architecture.clone(), weights)?;
    Ok(LoadedGat { manifest, net })
}

/// Loads an allocator manifest and the weights it names.
///
/// # Errors
/// [`LoadError`] naming the file, field or tensor at fault.
pub fn load(manifest_path: &Path) -> Result<LoadedGat, LoadError> {
    let (manifest, bytes) = read_manifest(manifest_path, |m: &GatManifest| &m.weights)?;
    from_parts(manifest, &bytes, manifest_path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> GatArch {
        GatArch {
            features: 4,
            embed: 6,
            heads: 2,
            head_dim: 3,
            layers: 2,
            pair_hidden: 5,
            pair_features: 2,
            leaky_relu_slope: 0.2,
            bn_eps: 1e-5,
        }
    }

    fn graph(seed: u64, nodes: usize, deciders: &[usize], tasks: &[usize]) -> GraphInput {
        let mut r = crate::net::init::uniform(seed);
        let pos: Vec<(f32, f32)> = (0..nodes).map(|_| (r(), r())).collect();
        GraphInput {
            nodes,
            features: (0..nodes * 4).map(|_| r()).collect(),
            dist: (0..nodes * nodes)
                .map(|k| {
                    let (a, b) = (pos[k / nodes], pos[k % nodes]);
                    (a.0 - b.0).abs() + (a.1 - b.1).abs()
                })
                .collect(),
            pair: (0..deciders.len() * tasks.len() * 2).map(|_| r()).collect(),
            deciders: deciders.to_vec(),
            tasks: tasks.to_vec(),
        }
    }

    /// A loss that weights every logit differently, so every path through the network counts.
    fn loss(net: &GatNet, graphs: &[&GraphInput], mode: Mode, tape: &mut GatTape) -> f64 {
        net.forward(graphs, mode, tape).expect("forward");
        tape.all_logits()
            .iter()
            .enumerate()
            .map(|(i, &l)| f64::from(l) * (0.3 + 0.17 * i as f64).sin() + 0.1 * f64::from(l * l))
            .sum()
    }

    #[test]
    fn gradients_match_finite_differences_in_both_modes() {
        let g1 = graph(1, 5, &[0, 1], &[2, 3, 4]);
        let g2 = graph(2, 4, &[0], &[1, 2, 3]);
        let graphs = [&g1, &g2];
        for mode in [Mode::Train, Mode::Eval] {
            let mut net = GatNet::new(small(), 7).expect("net");
            // Distance biases and batch-norm statistics away from their initial values.
            for (i, p) in net.params.iter_mut().enumerate() {
                *p += 0.05 * ((i as f32) * 0.7).sin();
            }
            net.running_mean.iter_mut().for_each(|m| *m = 0.1);
            net.running_var.iter_mut().for_each(|v| *v = 0.8);
            let mut tape = GatTape::default();
            loss(&net, &graphs, mode, &mut tape);
            let dl: Vec<f32> = tape
                .all_logits()
                .iter()
                .enumerate()
                .map(|(i, &l)| ((0.3 + 0.17 * i as f64).sin() + 0.2 * f64::from(l)) as f32)
                .collect();
            let mut grads = vec![0.0f32; net.len()];
            net.backward(&graphs, mode, &tape, &dl, &mut grads);
            let h = 3e-4f32;
            let mut worst = 0.0f64;
            for (i, &analytic) in grads.iter().enumerate() {
                let keep = net.params[i];
                net.params[i] = keep + h;
                let up = loss(&net, &graphs, mode, &mut tape);
                net.params[i] = keep - h;
                let down = loss(&net, &graphs, mode, &mut tape);
                net.params[i] = keep;
                let fd = (up - down) / (2.0 * f64::from(h));
                // f32 round-off in the loss is about 1e-3 of a unit of gradient at this step.
                let err = (fd - f64::from(analytic)).abs() / (5e-2 + fd.abs());
                worst = worst.max(err);
            }
            // A step of 1e-3 crosses LeakyReLU kinks of this small net; 3e-4 does not.
            assert!(
                worst < 3e-2,
                "{mode:?}: worst relative gradient error {worst}"
            );
        }
    }

    #[test]
    fn an_architecture_too_large_to_hold_is_refused_before_allocating() {
        let huge = GatArch {
            embed: 4096,
            heads: 64,
            head_dim: 64,
            layers: 16,
            ..small()
        };
        assert!(matches!(
            GatNet::from_safetensors(huge.clone(), &[]),
            Err(LoadError::Architecture(_))
        ));
        assert!(GatNet::new(huge, 1).is_err());
        let deep = GatArch {
            layers: 4000,
            ..small()
        };
        assert!(GatNet::new(deep, 1).is_err());
    }

    #[test]
    fn cross_entropy_gradient_is_softmax_minus_one_hot() {
        let logits = [1.0f32, 2.0, 0.5, -1.0, 0.0];
        let mut d = [0.0f32; 5];
        let l = cross_entropy(&logits, &[3, 2], &[Some(1), None], &mut d);
        let z: f32 = logits[..3].iter().map(|x| x.exp()).sum();
        assert!((l - (z.ln() - 2.0)).abs() < 1e-5);
        assert!((d[1] - (2.0f32.exp() / z - 1.0)).abs() < 1e-5);
        assert_eq!(&d[3..], &[0.0, 0.0]);
    }

    #[test]
    fn malformed_inputs_are_refused_not_panicked_on() {
        let net = GatNet::new(small(), 1).expect("net");
        let mut tape = GatTape::default();
        let mut g = graph(3, 4, &[0], &[1, 2]);
        g.deciders = vec![9];
        assert!(net.forward(&[&g], Mode::Eval, &mut tape).is_err());
        let mut g = graph(3, 4, &[0], &[1, 2]);
        g.dist.pop();
        assert!(net.forward(&[&g], Mode::Eval, &mut tape).is_err());
        let mut g = graph(3, 4, &[0], &[1, 2]);
        g.features[0] = f32::NAN;
        assert!(net.forward(&[&g], Mode::Eval, &mut tape).is_err());
        assert!(net.forward(&[], Mode::Eval, &mut tape).is_err());
    }

    #[test]
    fn export_and_load_round_trip_gives_the_same_logits() {
        let mut net = GatNet::new(small(), 4).expect("net");
        net.running_mean.iter_mut().for_each(|m| *m = 0.3);
        let bytes = crate::net::init::to_safetensors(&net.export()).expect("bytes");
        let back = GatNet::from_safetensors(small(), &bytes).expect("load");
        let g = graph(5, 6, &[0, 1], &[2, 3, 4, 5]);
        let (mut t1, mut t2) = (GatTape::default(), GatTape::default());
        net.forward(&[&g], Mode::Eval, &mut t1).expect("f1");
        back.forward(&[&g], Mode::Eval, &mut t2).expect("f2");
        assert_eq!(t1.all_logits(), t2.all_logits());
        assert_eq!(t1.logits(0).len(), 2 * 5);
        // A tensor of the wrong shape is named.
        let mut tensors = net.export();
        tensors[0].1 = vec![6, 5];
        tensors[0].2.extend([0.0; 6]);
        let bad = crate::net::init::to_safetensors(&tensors).expect("bytes");
        assert!(matches!(
            GatNet::from_safetensors(small(), &bad),
            Err(LoadError::Shape { .. })
        ));
    }
}
