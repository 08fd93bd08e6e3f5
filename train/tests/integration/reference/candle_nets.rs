//! The trainer's former networks, in candle (autodiff on the CPU): the actor in the layout of a
//! dense-branch `sar_actor` (so its tensors are what the embedded inference loads), and TD3's
//! critics of the same branch design with the action joined at the fusion stage
//! (REFERENCE.md section 2).

#![allow(dead_code)]

use candle_core::{Device, Result, Tensor, Var};
use policy::net::init::NamedTensor;
use policy::net::Architecture;
use policy::obs::{DEPTH_H, DEPTH_W, SCAN_SECTORS, STATE_LEN};
use world::rng::Rng;

/// Where each branch's input sits in a row of `policy::net::INPUT_LEN` values.
const DEPTH_LEN: usize = DEPTH_W * DEPTH_H;

/// One dense layer, weights `[out, in]` as PyTorch keeps them.
#[derive(Debug)]
pub struct Linear {
    w: Var,
    b: Var,
}

impl Linear {
    /// PyTorch's default initialisation: uniform in `+-1/sqrt(n_in)`.
    fn new(rng: &mut Rng, n_in: usize, n_out: usize, dev: &Device) -> Result<Self> {
        let k = 1.0 / (n_in as f64).sqrt();
        let w: Vec<f32> = (0..n_in * n_out)
            .map(|_| rng.uniform(-k, k) as f32)
            .collect();
        let b: Vec<f32> = (0..n_out).map(|_| rng.uniform(-k, k) as f32).collect();
        Ok(Self {
            w: Var::from_tensor(&Tensor::from_vec(w, (n_out, n_in), dev)?)?,
            b: Var::from_tensor(&Tensor::from_vec(b, n_out, dev)?)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.matmul(&self.w.as_tensor().t()?)?
            .broadcast_add(self.b.as_tensor())
    }
}

/// `max(x, s x)` written with relu, whose backward pass candle has.
fn leaky(x: &Tensor, slope: f64) -> Result<Tensor> {
    x.relu()?.affine(1.0 - slope, 0.0)? + x.affine(slope, 0.0)?
}

/// Which network a [`BranchNet`] is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Observation to action (tanh head, 3 outputs).
    Actor,
    /// Observation and action to Q (linear head, 1 output).
    Critic,
}

/// Depth, LiDAR and state branches, a fusion stack and a head.
#[derive(Debug)]
pub struct BranchNet {
    role: Role,
    depth: Vec<Linear>,
    lidar: Vec<Linear>,
    state: Vec<Linear>,
    fusion: Vec<Linear>,
    head: Linear,
    slope: f64,
}

/// Why an architecture cannot be trained here.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum NetError {
    /// Only dense-branch `sar_actor` networks are trained (no convolutions, no batch norm).
    #[error("the trainer trains sar_actor networks without convolutions or batch norm (variant \"dense\"); {0}")]
    Unsupported(String),
    /// A candle operation failed.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
    /// A tensor in a checkpoint is missing or has the wrong size.
    #[error("checkpoint tensor `{0}` is missing or has the wrong shape")]
    Checkpoint(String),
}

impl BranchNet {
    /// A freshly initialised network of `arch`'s widths.
    ///
    /// # Errors
    /// [`NetError::Unsupported`] for convolution branches, batch norm or an MLP.
    pub fn new(
        arch: &Architecture,
        role: Role,
        rng: &mut Rng,
    ) -> std::result::Result<Self, NetError> {
        let Architecture::SarActor {
            leaky_relu_slope,
            batch_norm,
            depth,
            lidar,
            state,
            fusion,
            ..
        } = arch
        else {
            return Err(NetError::Unsupported("got an mlp".into()));
        };
        if *batch_norm || !depth.blocks.is_empty() || !lidar.blocks.is_empty() {
            return Err(NetError::Unsupported(
                "this one has convolution blocks or batch norm".into(),
            ));
        }
        if depth.channels * depth.height * depth.width != DEPTH_LEN
            || lidar.channels * lidar.length != SCAN_SECTORS
            || state.size != STATE_LEN
        {
            return Err(NetError::Unsupported(
                "its inputs do not match the observation".into(),
            ));
        }
        let dev = Device::Cpu;
        let chain = |rng: &mut Rng, mut n_in: usize, widths: &[usize]| -> Result<_> {
            let mut v = Vec::new();
            for &o in widths {
                v.push(Linear::new(rng, n_in, o, &dev)?);
                n_in = o;
            }
            Ok((v, n_in))
        };
        let (d, de) = chain(rng, DEPTH_LEN, &depth.fc)?;
        let (l, le) = chain(rng, SCAN_SECTORS, &lidar.fc)?;
        let (s, se) = chain(rng, STATE_LEN, &state.fc)?;
        let extra = if role == Role::Critic { 3 } else { 0 };
        let (f, fe) = chain(rng, de + le + se + extra, fusion)?;
        let out = if role == Role::Critic { 1 } else { 3 };
        let head = Linear::new(rng, fe, out, &dev)?;
        Ok(Self {
            role,
            depth: d,
            lidar: l,
            state: s,
            fusion: f,
            head,
            slope: f64::from(*leaky_relu_slope),
        })
    }

    /// Runs a batch: `x` is `[batch, INPUT_LEN]` normalised observations, `action` (critics
    /// only) `[batch, 3]`. Actor: `[batch, 3]` in (-1, 1); critic: `[batch, 1]`.
    ///
    /// # Errors
    /// A candle error (shape mismatch).
    pub fn forward(&self, x: &Tensor, action: Option<&Tensor>) -> Result<Tensor> {
        let branch = |layers: &[Linear], start: usize, len: usize| -> Result<Tensor> {
            let mut h = x.narrow(1, start, len)?;
            for l in layers {
                h = l.forward(&h)?.tanh()?;
            }
            Ok(h)
        };
        let d = branch(&self.depth, 0, DEPTH_LEN)?;
        let l = branch(&self.lidar, DEPTH_LEN, SCAN_SECTORS)?;
        let s = branch(&self.state, DEPTH_LEN + SCAN_SECTORS, STATE_LEN)?;
        let mut h = match (self.role, action) {
            (Role::Critic, Some(a)) => Tensor::cat(&[&d, &l, &s, a], 1)?,
            _ => Tensor::cat(&[&d, &l, &s], 1)?,
        };
        for f in &self.fusion {
            h = leaky(&f.forward(&h)?, self.slope)?;
        }
        let out = self.head.forward(&h)?;
        match self.role {
            Role::Actor => out.tanh(),
            Role::Critic => Ok(out),
        }
    }

    /// Every parameter with its PyTorch-style name, in a stable order.
    pub fn named(&self) -> Vec<(String, &Var)> {
        let mut v = Vec::new();
        for (name, layers) in [
            ("depth", &self.depth),
            ("lidar", &self.lidar),
            ("state", &self.state),
            ("fusion", &self.fusion),
        ] {
            for (j, l) in layers.iter().enumerate() {
                v.push((format!("{name}.fc{j}.weight"), &l.w));
                v.push((format!("{name}.fc{j}.bias"), &l.b));
            }
        }
        v.push(("head.weight".into(), &self.head.w));
        v.push(("head.bias".into(), &self.head.b));
        v
    }

    /// The parameters, in [`BranchNet::named`] order.
    pub fn vars(&self) -> Vec<Var> {
        self.named().into_iter().map(|(_, v)| v.clone()).collect()
    }

    /// The parameters as `(name, shape, values)`, ready for `policy::net::init::to_safetensors`.
    ///
    /// # Errors
    /// A candle error.
    pub fn export(&self) -> Result<Vec<NamedTensor>> {
        self.named()
            .into_iter()
            .map(|(n, v)| {
                let t = v.as_tensor();
                Ok((n, t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?))
            })
            .collect()
    }

    /// Sets every parameter from `(name, values)` pairs (a checkpoint), with `prefix` before
    /// each name.
    ///
    /// # Errors
    /// [`NetError::Checkpoint`] naming a missing or wrongly sized tensor.
    pub fn import(
        &self,
        prefix: &str,
        get: &dyn Fn(&str) -> Option<Vec<f32>>,
    ) -> std::result::Result<(), NetError> {
        for (n, v) in self.named() {
            let key = format!("{prefix}{n}");
            let data = get(&key).ok_or_else(|| NetError::Checkpoint(key.clone()))?;
            let t = v.as_tensor();
            if data.len() != t.elem_count() {
                return Err(NetError::Checkpoint(key));
            }
            v.set(&Tensor::from_vec(data, t.dims(), t.device())?)?;
        }
        Ok(())
    }

    /// Copies `other`'s parameters into this network (same layout).
    ///
    /// # Errors
    /// A candle error.
    pub fn copy_from(&self, other: &BranchNet) -> Result<()> {
        for (a, b) in self.vars().iter().zip(other.vars()) {
            a.set(&b.as_tensor().detach())?;
        }
        Ok(())
    }

    /// Polyak averaging: `self = (1 - tau) self + tau other`.
    ///
    /// # Errors
    /// A candle error.
    pub fn soft_update(&self, other: &BranchNet, tau: f64) -> Result<()> {
        for (a, b) in self.vars().iter().zip(other.vars()) {
            let mixed =
                (a.as_tensor().affine(1.0 - tau, 0.0)? + b.as_tensor().affine(tau, 0.0)?)?;
            a.set(&mixed.detach())?;
        }
        Ok(())
    }
}
