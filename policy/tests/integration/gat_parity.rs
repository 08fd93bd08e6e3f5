//! Parity of the graph-attention allocator network (`policy::gat`) with an independent candle
//! implementation written as whole-graph tensor operations: logits in both batch-norm modes,
//! and every parameter's gradient in training mode against candle's autograd.

use candle_core::{Device, Tensor, Var, D};
use policy::gat::{GatArch, GatNet, GatTape, GraphInput, Mode};
use std::collections::HashMap;

fn arch() -> GatArch {
    GatArch {
        pair_features: 3,
        ..GatArch::paper(9)
    }
}

fn graph(seed: u64, nodes: usize, deciders: &[usize], tasks: &[usize]) -> GraphInput {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut r = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let pos: Vec<(f32, f32)> = (0..nodes).map(|_| (2.0 * r(), 2.0 * r())).collect();
    GraphInput {
        nodes,
        features: (0..nodes * 9).map(|_| r()).collect(),
        dist: (0..nodes * nodes)
            .map(|k| {
                let (a, b) = (pos[k / nodes], pos[k % nodes]);
                (a.0 - b.0).abs() + (a.1 - b.1).abs()
            })
            .collect(),
        pair: (0..deciders.len() * tasks.len() * 3).map(|_| r()).collect(),
        deciders: deciders.to_vec(),
        tasks: tasks.to_vec(),
    }
}

fn leaky(x: &Tensor, slope: f64) -> candle_core::Result<Tensor> {
    x.maximum(&(x * slope)?)
}

fn softmax_last(x: &Tensor) -> candle_core::Result<Tensor> {
    let e = x.broadcast_sub(&x.max_keepdim(D::Minus1)?)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(D::Minus1)?)
}

/// The candle network: parameters as variables (for autograd), statistics as tensors.
struct Reference {
    a: GatArch,
    p: HashMap<String, Var>,
    stats: HashMap<String, Tensor>,
}

impl Reference {
    fn new(net: &GatNet) -> candle_core::Result<Self> {
        let mut p = HashMap::new();
        let mut stats = HashMap::new();
        for (name, shape, data) in net.export() {
            let t = Tensor::from_slice(&data, shape.as_slice(), &Device::Cpu)?;
            if name.contains("running") {
                stats.insert(name, t);
            } else {
                p.insert(name, Var::from_tensor(&t)?);
            }
        }
        Ok(Self {
            a: net.arch().clone(),
            p,
            stats,
        })
    }

    fn w(&self, n: &str) -> &Tensor {
        self.p[n].as_tensor()
    }

    /// Logits of one graph, `deciders x (tasks + 1)`.
    fn logits(&self, g: &GraphInput, train: bool) -> candle_core::Result<Tensor> {
        let a = &self.a;
        let (n, slope) = (g.nodes, f64::from(a.leaky_relu_slope));
        let dev = &Device::Cpu;
        let x = Tensor::from_slice(&g.features, (n, a.features), dev)?;
        let dist = Tensor::from_slice(&g.dist, (n, n), dev)?;
        let z = x
            .matmul(&self.w("embed.weight").t()?)?
            .broadcast_add(self.w("embed.bias"))?;
        let (mean, var) = if train {
            let m = z.mean_keepdim(0)?;
            let v = z.broadcast_sub(&m)?.sqr()?.mean_keepdim(0)?;
            (m, v)
        } else {
            (
                self.stats["embed.bn.running_mean"].unsqueeze(0)?,
                self.stats["embed.bn.running_var"].unsqueeze(0)?,
            )
        };
        let zh = z
            .broadcast_sub(&mean)?
            .broadcast_div(&(var + f64::from(a.bn_eps))?.sqrt()?)?;
        let mut h = leaky(
            &zh.broadcast_mul(self.w("embed.bn.weight"))?
                .broadcast_add(self.w("embed.bn.bias"))?,
            slope,
        )?;
        let (k, fd) = (a.heads, a.head_dim);
        for l in 0..a.layers {
            let gm = h.matmul(&self.w(&format!("gat{l}.weight")).t()?)?; // n x k*fd
            let g3 = gm.reshape((n, k, fd))?;
            let s = g3
                .broadcast_mul(&self.w(&format!("gat{l}.att_src")).unsqueeze(0)?)?
                .sum(2)?; // n x k
            let t = g3
                .broadcast_mul(&self.w(&format!("gat{l}.att_dst")).unsqueeze(0)?)?
                .sum(2)?;
            let e = s.t()?.unsqueeze(2)?.broadcast_add(&t.t()?.unsqueeze(1)?)?; // k x n x n
            let e = leaky(&e, slope)?.broadcast_add(
                &self
                    .w(&format!("gat{l}.dist"))
                    .reshape((k, 1, 1))?
                    .broadcast_mul(&dist.unsqueeze(0)?)?,
            )?;
            let alpha = softmax_last(&e)?;
            let out = alpha.matmul(&g3.transpose(0, 1)?.contiguous()?)?; // k x n x fd
            let out = out.transpose(0, 1)?.contiguous()?.reshape((n, k * fd))?;
            h = leaky(&out.broadcast_add(self.w(&format!("gat{l}.bias")))?, slope)?;
        }
        let ids = |v: &[usize]| {
            let v: Vec<u32> = v.iter().map(|&i| i as u32).collect();
            Tensor::from_slice(&v, v.len(), dev)
        };
        let (di, ti) = (ids(&g.deciders)?, ids(&g.tasks)?);
        let hv = h
            .index_select(&di, 0)?
            .matmul(&self.w("head.vehicle.weight").t()?)?
            .broadcast_add(self.w("head.bias"))?; // D x P
        let ht = h
            .index_select(&ti, 0)?
            .matmul(&self.w("head.task.weight").t()?)?; // M x P
        let (nd, nt) = (g.deciders.len(), g.tasks.len());
        let pair = Tensor::from_slice(&g.pair, (nd * nt, a.pair_features), dev)?
            .matmul(&self.w("head.pair").t()?)?
            .reshape((nd, nt, a.pair_hidden))?;
        let u = hv
            .unsqueeze(1)?
            .broadcast_add(&ht.unsqueeze(0)?)?
            .broadcast_add(&pair)?; // D x M x P
        let idle = hv.broadcast_add(self.w("head.idle"))?.unsqueeze(1)?; // D x 1 x P
        let u = leaky(&Tensor::cat(&[&u, &idle], 1)?, slope)?;
        let out_w = self.w("head.out.weight").reshape((1, 1, a.pair_hidden))?;
        u.broadcast_mul(&out_w)?
            .sum(2)?
            .broadcast_add(self.w("head.out.bias"))
    }
}

fn trained_like(seed: u64) -> GatNet {
    let mut net = GatNet::new(arch(), seed).expect("net");
    for (i, p) in net.params.iter_mut().enumerate() {
        *p += 0.1 * ((i as f32) * 0.37 + seed as f32).sin();
    }
    for (c, (m, v)) in net
        .running_mean
        .iter_mut()
        .zip(&mut net.running_var)
        .enumerate()
    {
        *m = 0.2 * (c as f32).cos();
        *v = 0.6 + 0.3 * (c as f32 * 0.5).sin().abs();
    }
    net
}

#[test]
fn logits_match_candle_in_both_modes() {
    for seed in 1..=3u64 {
        let net = trained_like(seed);
        let reference = Reference::new(&net).expect("candle");
        let g = graph(seed, 14, &[0, 2], &[3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13]);
        for (mode, train) in [(Mode::Eval, false), (Mode::Train, true)] {
            let mut tape = GatTape::default();
            net.forward(&[&g], mode, &mut tape).expect("forward");
            let theirs: Vec<f32> = reference
                .logits(&g, train)
                .expect("candle forward")
                .flatten_all()
                .and_then(|t| t.to_vec1())
                .expect("values");
            let ours = tape.logits(0);
            assert_eq!(ours.len(), theirs.len());
            for (a, b) in ours.iter().zip(&theirs) {
                assert!(
                    (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                    "seed {seed} {mode:?}: {a} vs {b}"
                );
            }
        }
    }
}

#[test]
fn gradients_match_candle_autograd_in_training_mode() {
    let net = trained_like(5);
    let reference = Reference::new(&net).expect("candle");
    let g = graph(8, 10, &[0, 1, 2], &[3, 4, 5, 6, 7, 8, 9]);
    let mut tape = GatTape::default();
    net.forward(&[&g], Mode::Train, &mut tape).expect("forward");
    // Loss: a fixed weighting of the logits.
    let coef: Vec<f32> = (0..tape.logits(0).len())
        .map(|i| ((i as f32) * 0.61).sin())
        .collect();
    let mut grads = vec![0.0f32; net.len()];
    net.backward(&[&g], Mode::Train, &tape, &coef, &mut grads);
    let logits = reference.logits(&g, true).expect("candle");
    let c = Tensor::from_slice(&coef, logits.shape(), &Device::Cpu).expect("coef");
    let loss = (logits * c).and_then(|t| t.sum_all()).expect("loss");
    let store = loss.backward().expect("backward");
    let mut off = 0;
    for (name, shape) in net.names() {
        let n: usize = shape.iter().product();
        let theirs: Vec<f32> = store
            .get(reference.p[&name].as_tensor())
            .map(|t| t.flatten_all().and_then(|t| t.to_vec1()).expect("grad"))
            .unwrap_or_else(|| vec![0.0; n]);
        for (i, (a, b)) in grads[off..off + n].iter().zip(&theirs).enumerate() {
            assert!(
                (a - b).abs() <= 1e-3 * (1.0 + b.abs()),
                "{name}[{i}]: ours {a}, candle {b}"
            );
        }
        off += n;
    }
}
