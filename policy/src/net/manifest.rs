//! The policy manifest: architecture, input shapes and normalisation, action scaling,
//! provenance. JSON, beside a safetensors weights file.

use serde::{Deserialize, Serialize};

/// Manifest format version this code reads.
pub const MANIFEST_VERSION: u32 = 1;

/// One network and everything needed to use it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    /// Always "sar-policy".
    pub format: String,
    /// Format version; must be [`MANIFEST_VERSION`].
    pub version: u32,
    /// Weights file, relative to the manifest.
    pub weights: String,
    /// Layer structure.
    pub architecture: Architecture,
    /// Observation layout version the policy was trained on (`policy::obs::OBS_VERSION`).
    pub obs_version: u32,
    /// Input normalisation.
    pub normalisation: Normalisation,
    /// What action 1.0 means in physical units.
    pub action_scale: ActionScale,
    /// Decisions per second the policy was trained at. The flight loop asks it for a new
    /// action this often and holds the action in between (its safety layer still runs on
    /// every control decision). Absent: a new action on every control decision.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub decision_hz: Option<f32>,
    /// A discrete action set (the DQN family's): the head then gives one linear score per
    /// entry, and the entry of the highest score is the action (in units of `action_scale`).
    /// Absent: the head is three tanh outputs, the action itself.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub discrete_actions: Option<Vec<[f32; 3]>>,
    /// Where the weights come from.
    pub provenance: Provenance,
}

/// Network structure; the paper's full size and smaller variants are the same code.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Architecture {
    /// The SAR paper's three-branch actor (REFERENCE.md section 2).
    SarActor {
        /// LeakyReLU negative slope.
        leaky_relu_slope: f32,
        /// Batch norm after every convolution (folded into it at load).
        batch_norm: bool,
        /// Batch-norm epsilon.
        bn_eps: f32,
        /// Depth-image branch.
        depth: ConvBranch2d,
        /// LiDAR branch.
        lidar: ConvBranch1d,
        /// State branch.
        state: DenseBranch,
        /// Widths of the fusion layers (LeakyReLU); a linear layer with tanh to 3 follows.
        fusion: Vec<usize>,
    },
    /// A plain MLP over a flat observation (the swarm paper's 37-d observation).
    Mlp {
        /// Input length.
        input: usize,
        /// Hidden widths (tanh).
        hidden: Vec<usize>,
        /// Output length (tanh).
        output: usize,
    },
    /// A fuzzy rule base over potential-field features (`policy::fuzzy`): tensor `theta`,
    /// `[rules][discrete_actions]`, whose greedy action flies.
    FuzzyRules {
        /// Features and labels version (`policy::fuzzy::FEATURES_VERSION`).
        features_version: u32,
        /// Rules (`policy::fuzzy::RULES`).
        rules: usize,
    },
}

/// Convolution blocks over an image, each followed by a 2 x 2 max-pool; then dense layers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvBranch2d {
    /// Input channels.
    pub channels: usize,
    /// Input rows.
    pub height: usize,
    /// Input columns.
    pub width: usize,
    /// Output channels of each convolution, grouped by block.
    pub blocks: Vec<Vec<usize>>,
    /// Square kernel size (odd).
    pub kernel: usize,
    /// Widths of the dense layers after flattening (tanh).
    pub fc: Vec<usize>,
}

/// Convolution blocks over a 1-D signal, each followed by a max-pool by 2; then dense layers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConvBranch1d {
    /// Input channels.
    pub channels: usize,
    /// Input length.
    pub length: usize,
    /// Output channels of each convolution, grouped by block.
    pub blocks: Vec<Vec<usize>>,
    /// Kernel size (odd).
    pub kernel: usize,
    /// Widths of the dense layers after flattening (tanh).
    pub fc: Vec<usize>,
}

/// Dense layers over the state vector (tanh).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenseBranch {
    /// Input length.
    pub size: usize,
    /// Widths (tanh).
    pub fc: Vec<usize>,
}

/// How raw observation values become network inputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Normalisation {
    /// Depth metres are multiplied by this.
    pub depth_scale: f32,
    /// Scan metres are multiplied by this.
    pub lidar_scale: f32,
    /// State vector: `(x - mean) / std`.
    pub state_mean: Vec<f32>,
    /// State vector standard deviations (> 0).
    pub state_std: Vec<f32>,
}

/// Physical meaning of action 1.0.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActionScale {
    /// Forward speed, m/s.
    pub vx_m_s: f32,
    /// Yaw rate, rad/s.
    pub yaw_rate_rad_s: f32,
    /// Vertical speed, m/s.
    pub vz_m_s: f32,
}

/// Where the weights come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    /// What trained it (program, commit, algorithm).
    pub trained_by: String,
    /// When (ISO 8601).
    pub date: String,
    /// Training arenas.
    pub arenas: Vec<String>,
    /// Validation score in words (e.g. "304/320 goals, 2 collisions").
    pub validation: String,
}
