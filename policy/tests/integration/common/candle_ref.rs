//! The same networks built from the same tensors with candle, batch norm applied explicitly
//! (not folded): the independent implementation for parity tests and the benchmark.

#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use policy::net::Architecture;
use std::collections::HashMap;

/// Tensors by name on the CPU.
pub struct CandleNet {
    arch: Architecture,
    t: HashMap<String, Tensor>,
}

fn leaky(x: &Tensor, slope: f64) -> candle_core::Result<Tensor> {
    x.maximum(&(x * slope)?)
}

impl CandleNet {
    /// Builds from `(name, shape, data)` triples.
    pub fn new(
        arch: &Architecture,
        tensors: &[(String, Vec<usize>, Vec<f32>)],
    ) -> candle_core::Result<Self> {
        let mut t = HashMap::new();
        for (name, shape, data) in tensors {
            t.insert(
                name.clone(),
                Tensor::from_slice(data, shape.as_slice(), &Device::Cpu)?,
            );
        }
        Ok(Self {
            arch: arch.clone(),
            t,
        })
    }

    fn get(&self, name: &str) -> &Tensor {
        &self.t[name]
    }

    fn dense(&self, p: &str, x: &Tensor) -> candle_core::Result<Tensor> {
        let w = self.get(&format!("{p}.weight"));
        let b = self.get(&format!("{p}.bias"));
        x.matmul(&w.t()?)?.broadcast_add(b)
    }

    fn bn(&self, p: &str, y: &Tensor, eps: f64, dims: usize) -> candle_core::Result<Tensor> {
        let shape: Vec<usize> = if dims == 4 {
            vec![1, usize::MAX, 1, 1]
        } else {
            vec![1, usize::MAX, 1]
        };
        let c = y.dim(1)?;
        let shape: Vec<usize> = shape
            .into_iter()
            .map(|s| if s == usize::MAX { c } else { s })
            .collect();
        let r = |n: &str| self.get(&format!("{p}.bn.{n}")).reshape(shape.as_slice());
        let (g, b, m, v) = (
            r("weight")?,
            r("bias")?,
            r("running_mean")?,
            r("running_var")?,
        );
        let denom = (v + eps)?.sqrt()?;
        y.broadcast_sub(&m)?
            .broadcast_div(&denom)?
            .broadcast_mul(&g)?
            .broadcast_add(&b)
    }

    /// Runs the SAR actor on one sample.
    pub fn actor(
        &self,
        depth: &[f32],
        lidar: &[f32],
        state: &[f32],
    ) -> candle_core::Result<Vec<f32>> {
        let Architecture::SarActor {
            leaky_relu_slope,
            batch_norm,
            bn_eps,
            depth: d,
            lidar: l,
            state: s,
            fusion,
        } = &self.arch
        else {
            panic!("not an actor");
        };
        let slope = f64::from(*leaky_relu_slope);
        let eps = f64::from(*bn_eps);
        let mut x = Tensor::from_slice(depth, (1, d.channels, d.height, d.width), &Device::Cpu)?;
        for (bi, block) in d.blocks.iter().enumerate() {
            for ci in 0..block.len() {
                let p = format!("depth.block{bi}.conv{ci}");
                let b = self.get(&format!("{p}.bias")).reshape((1, (), 1, 1))?;
                x = x
                    .conv2d(self.get(&format!("{p}.weight")), d.kernel / 2, 1, 1, 1)?
                    .broadcast_add(&b)?;
                if *batch_norm {
                    x = self.bn(&p, &x, eps, 4)?;
                }
                x = leaky(&x, slope)?;
            }
            x = x.max_pool2d(2)?;
        }
        let mut x = x.flatten_all()?.unsqueeze(0)?;
        for j in 0..d.fc.len() {
            x = self.dense(&format!("depth.fc{j}"), &x)?.tanh()?;
        }
        let de = x;
        let mut x = Tensor::from_slice(lidar, (1, l.channels, l.length), &Device::Cpu)?;
        for (bi, block) in l.blocks.iter().enumerate() {
            for ci in 0..block.len() {
                let p = format!("lidar.block{bi}.conv{ci}");
                let b = self.get(&format!("{p}.bias")).reshape((1, (), 1))?;
                x = x
                    .conv1d(self.get(&format!("{p}.weight")), l.kernel / 2, 1, 1, 1)?
                    .broadcast_add(&b)?;
                if *batch_norm {
                    x = self.bn(&p, &x, eps, 3)?;
                }
                x = leaky(&x, slope)?;
            }
            let (n, c, len) = x.dims3()?;
            x = x
                .reshape((n, c, 1, len))?
                .max_pool2d_with_stride((1, 2), (1, 2))?;
            let len2 = x.dim(3)?;
            x = x.reshape((n, c, len2))?;
        }
        let mut x = x.flatten_all()?.unsqueeze(0)?;
        for j in 0..l.fc.len() {
            x = self.dense(&format!("lidar.fc{j}"), &x)?.tanh()?;
        }
        let le = x;
        let mut x = Tensor::from_slice(state, (1, s.size), &Device::Cpu)?;
        for j in 0..s.fc.len() {
            x = self.dense(&format!("state.fc{j}"), &x)?.tanh()?;
        }
        let mut x = Tensor::cat(&[&de, &le, &x], 1)?;
        for j in 0..fusion.len() {
            x = leaky(&self.dense(&format!("fusion.fc{j}"), &x)?, slope)?;
        }
        let y = self.dense("head", &x)?.tanh()?;
        y.flatten_all()?.to_dtype(DType::F32)?.to_vec1()
    }

    /// Runs the MLP on one sample.
    pub fn mlp(&self, input: &[f32]) -> candle_core::Result<Vec<f32>> {
        let Architecture::Mlp { hidden, .. } = &self.arch else {
            panic!("not an mlp")
        };
        let mut x = Tensor::from_slice(input, (1, input.len()), &Device::Cpu)?;
        for j in 0..hidden.len() {
            x = self.dense(&format!("mlp.fc{j}"), &x)?.tanh()?;
        }
        self.dense("head", &x)?.tanh()?.flatten_all()?.to_vec1()
    }
}
