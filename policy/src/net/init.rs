//! Architecture variants, the tensor list an architecture needs, seeded random weights, and
//! safetensors writing: what tests, benchmarks and the trainer use to make weight files.

use super::manifest::{
    ActionScale, Architecture, ConvBranch1d, ConvBranch2d, DenseBranch, Manifest, Normalisation,
    Provenance, MANIFEST_VERSION,
};
use crate::obs::{
    DEPTH_CLIP_M, DEPTH_H, DEPTH_W, OBS_VERSION, SCAN_CLIP_M, SCAN_SECTORS, STATE_LEN,
};
use safetensors::{Dtype, View};
use std::borrow::Cow;

/// A tensor by name: `(name, shape, values)`, as weight files are written.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// The named variants: `default` (sized for a Jetson-class CPU and the observation builder's
/// 16 x 12 depth), `paper` (the SAR paper's layer counts at a 64 x 48 depth image), `dense`
/// (the same three branches without convolutions: what the trainer trains on a 2-core CPU),
/// `mlp37` (the swarm paper's 37-d observation).
pub fn variant(name: &str) -> Option<Architecture> {
    Some(match name {
        // Two conv blocks (2 x 8, 2 x 16 channels) over 16 x 12, three over the 72-sector scan:
        // about 60 k weights, a few tens of microseconds per decision.
        "default" => Architecture::SarActor {
            leaky_relu_slope: 0.01,
            batch_norm: true,
            bn_eps: 1e-5,
            depth: ConvBranch2d {
                channels: 1,
                height: DEPTH_H,
                width: DEPTH_W,
                blocks: vec![vec![8, 8], vec![16, 16]],
                kernel: 3,
                fc: vec![64, 64],
            },
            lidar: ConvBranch1d {
                channels: 1,
                length: SCAN_SECTORS,
                blocks: vec![vec![8, 8], vec![16, 16], vec![16]],
                kernel: 5,
                fc: vec![64],
            },
            state: DenseBranch {
                size: STATE_LEN,
                fc: vec![64],
            },
            fusion: vec![128, 64, 64, 32, 32],
        },
        // REFERENCE.md section 2: 8 conv2d in 4 blocks, 2 FC to 128; 5 conv1d in 3 blocks, one
        // FC to 128; state FC 128; 5 fusion layers.
        "paper" => Architecture::SarActor {
            leaky_relu_slope: 0.01,
            batch_norm: true,
            bn_eps: 1e-5,
            depth: ConvBranch2d {
                channels: 1,
                height: 48,
                width: 64,
                blocks: vec![vec![16, 16], vec![32, 32], vec![64, 64], vec![64, 64]],
                kernel: 3,
                fc: vec![128, 128],
            },
            lidar: ConvBranch1d {
                channels: 1,
                length: SCAN_SECTORS,
                blocks: vec![vec![16, 16], vec![32, 32], vec![32]],
                kernel: 5,
                fc: vec![128],
            },
            state: DenseBranch {
                size: STATE_LEN,
                fc: vec![128],
            },
            fusion: vec![256, 256, 128, 128, 64],
        },
        // No convolution blocks: each branch is dense from its flattened input, so training
        // needs only dense backward passes (about 20 k weights).
        "dense" => Architecture::SarActor {
            leaky_relu_slope: 0.01,
            batch_norm: false,
            bn_eps: 1e-5,
            depth: ConvBranch2d {
                channels: 1,
                height: DEPTH_H,
                width: DEPTH_W,
                blocks: Vec::new(),
                kernel: 3,
                fc: vec![32],
            },
            lidar: ConvBranch1d {
                channels: 1,
                length: SCAN_SECTORS,
                blocks: Vec::new(),
                kernel: 3,
                fc: vec![32],
            },
            state: DenseBranch {
                size: STATE_LEN,
                fc: vec![32],
            },
            fusion: vec![64, 64],
        },
        "mlp37" => Architecture::Mlp {
            input: 37,
            hidden: vec![64, 64],
            output: 3,
        },
        _ => return None,
    })
}

/// Every tensor `arch` needs, with its shape, in a stable order.
pub fn tensor_specs(arch: &Architecture) -> Vec<(String, Vec<usize>)> {
    let mut v = Vec::new();
    let dense = |v: &mut Vec<(String, Vec<usize>)>, p: String, i: usize, o: usize| {
        v.push((format!("{p}.weight"), vec![o, i]));
        v.push((format!("{p}.bias"), vec![o]));
    };
    match arch {
        Architecture::SarActor {
            batch_norm,
            depth,
            lidar,
            state,
            fusion,
            ..
        } => {
            let conv = |v: &mut Vec<(String, Vec<usize>)>, p: String, shape: Vec<usize>| {
                let c_out = shape[0];
                v.push((format!("{p}.weight"), shape));
                v.push((format!("{p}.bias"), vec![c_out]));
                if *batch_norm {
                    for s in ["weight", "bias", "running_mean", "running_var"] {
                        v.push((format!("{p}.bn.{s}"), vec![c_out]));
                    }
                }
            };
            let (mut c, mut h, mut w) = (depth.channels, depth.height, depth.width);
            for (bi, b) in depth.blocks.iter().enumerate() {
                for (ci, &co) in b.iter().enumerate() {
                    conv(
                        &mut v,
                        format!("depth.block{bi}.conv{ci}"),
                        vec![co, c, depth.kernel, depth.kernel],
                    );
                    c = co;
                }
                h /= 2;
                w /= 2;
            }
            let mut n_in = c * h * w;
            for (j, &o) in depth.fc.iter().enumerate() {
                dense(&mut v, format!("depth.fc{j}"), n_in, o);
                n_in = o;
            }
            let d_emb = n_in;
            let (mut c, mut n) = (lidar.channels, lidar.length);
            for (bi, b) in lidar.blocks.iter().enumerate() {
                for (ci, &co) in b.iter().enumerate() {
                    conv(
                        &mut v,
                        format!("lidar.block{bi}.conv{ci}"),
                        vec![co, c, lidar.kernel],
                    );
                    c = co;
                }
                n /= 2;
            }
            let mut n_in = c * n;
            for (j, &o) in lidar.fc.iter().enumerate() {
                dense(&mut v, format!("lidar.fc{j}"), n_in, o);
                n_in = o;
            }
            let l_emb = n_in;
            let mut n_in = state.size;
            for (j, &o) in state.fc.iter().enumerate() {
                dense(&mut v, format!("state.fc{j}"), n_in, o);
                n_in = o;
            }
            let mut n_in = d_emb + l_emb + n_in;
            for (j, &o) in fusion.iter().enumerate() {
                dense(&mut v, format!("fusion.fc{j}"), n_in, o);
                n_in = o;
            }
            dense(&mut v, "head".into(), n_in, 3);
        }
        Architecture::Mlp {
            input,
            hidden,
            output,
        } => {
            let mut n_in = *input;
            for (j, &o) in hidden.iter().enumerate() {
                dense(&mut v, format!("mlp.fc{j}"), n_in, o);
                n_in = o;
            }
            dense(&mut v, "head".into(), n_in, *output);
        }
        // Its width is the action set's, which the architecture does not give.
        Architecture::FuzzyRules { .. } => {}
    }
    v
}

/// A seeded xorshift stream of uniform numbers in [-1, 1) for weight initialisation.
pub(crate) fn uniform(seed: u64) -> impl FnMut() -> f32 {
    let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Seeded pseudo-random weights (fan-in scaled; batch-norm statistics away from identity so
/// folding is exercised).
pub fn random_tensors(arch: &Architecture, seed: u64) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    let mut next = uniform(seed);
    tensor_specs(arch)
        .into_iter()
        .map(|(name, shape)| {
            let n: usize = shape.iter().product();
            let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
            let scale = (3.0 / fan_in as f32).sqrt();
            let data: Vec<f32> = (0..n)
                .map(|_| {
                    let r = next();
                    if name.ends_with("running_var") {
                        0.5 + r.abs()
                    } else if name.ends_with("bn.weight") {
                        1.0 + 0.3 * r
                    } else if name.contains(".bn.") {
                        0.2 * r
                    } else if name.ends_with("bias") {
                        0.1 * r
                    } else {
                        scale * r
                    }
                })
                .collect();
            (name, shape, data)
        })
        .collect()
}

struct F32View<'a> {
    shape: &'a [usize],
    bytes: Vec<u8>,
}

impl View for &F32View<'_> {
    fn dtype(&self) -> Dtype {
        Dtype::F32
    }
    fn shape(&self) -> &[usize] {
        self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// Serialises tensors as safetensors bytes.
///
/// # Errors
/// The safetensors error as text (only on inconsistent shapes).
pub fn to_safetensors(tensors: &[(String, Vec<usize>, Vec<f32>)]) -> Result<Vec<u8>, String> {
    let views: Vec<(String, F32View)> = tensors
        .iter()
        .map(|(n, s, d)| {
            (
                n.clone(),
                F32View {
                    shape: s,
                    bytes: d.iter().flat_map(|x| x.to_le_bytes()).collect(),
                },
            )
        })
        .collect();
    let refs: Vec<(&str, &F32View)> = views.iter().map(|(n, v)| (n.as_str(), v)).collect();
    safetensors::serialize(refs, None).map_err(|e| e.to_string())
}

/// A manifest for `arch` with neutral normalisation, for weights made by `trained_by`.
pub fn manifest_for(arch: Architecture, weights: &str, trained_by: &str) -> Manifest {
    let state_len = match &arch {
        Architecture::SarActor { state, .. } => state.size,
        Architecture::Mlp { input, .. } => *input,
        Architecture::FuzzyRules { .. } => crate::obs::STATE_LEN,
    };
    Manifest {
        format: "sar-policy".into(),
        version: MANIFEST_VERSION,
        weights: weights.into(),
        architecture: arch,
        obs_version: OBS_VERSION,
        normalisation: Normalisation {
            depth_scale: 1.0 / DEPTH_CLIP_M,
            lidar_scale: 1.0 / SCAN_CLIP_M,
            state_mean: vec![0.0; state_len],
            state_std: vec![1.0; state_len],
        },
        action_scale: ActionScale {
            vx_m_s: 0.8,
            yaw_rate_rad_s: 1.0,
            vz_m_s: 0.3,
        },
        decision_hz: None,
        discrete_actions: None,
        provenance: Provenance {
            trained_by: trained_by.into(),
            date: String::new(),
            arenas: Vec::new(),
            validation: "not validated".into(),
        },
    }
}
