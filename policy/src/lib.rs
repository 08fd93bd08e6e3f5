//! Guidance policies and the one observation builder they share.
//!
//! - [`obs`]: [`obs::build`] turns the estimate, the current goal and the latest sensor samples
//!   into an [`obs::Observation`]; the flight loop, training and tests all call it.
//! - [`apf`]: the artificial-potential-field controller of the SAR paper (REFERENCE.md section
//!   3), the baseline any learned policy must beat and the reference of its reward.
//! - [`net`]: embedded inference of the learned actor (and an MLP variant) from a manifest and
//!   safetensors weights; no ONNX runtime, no framework in the hot path.
//! - [`fuzzy`]: the fuzzy rule base over potential-field features (a baseline learner's
//!   policy, flown through a manifest like a network).
//! - `gat` (feature `training`): the graph-attention task allocator's network (inference and
//!   training passes), used by `team::gat`; the onboard binary does not link it.
//! - [`Action`]: `[vx, yaw_rate, vz]` in [-1, 1], scaled to the vehicle's limits by the caller.

pub mod apf;
pub mod fuzzy;
#[cfg(feature = "training")]
pub mod gat;
pub mod net;
pub mod obs;

/// A normalised guidance action, each component in [-1, 1].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Action {
    /// Forward speed (body frame), fraction of the limit.
    pub vx: f32,
    /// Yaw rate, positive clockwise seen from above, fraction of the limit.
    pub yaw_rate: f32,
    /// Vertical speed, positive up, fraction of the limit.
    pub vz_up: f32,
}

impl Action {
    /// The action as `[vx, yaw_rate, vz_up]`.
    pub fn to_array(self) -> [f32; 3] {
        [self.vx, self.yaw_rate, self.vz_up]
    }

    /// Each component clamped to [-1, 1]; NaN becomes 0.
    pub fn clamped(self) -> Self {
        let c = |x: f32| if x.is_nan() { 0.0 } else { x.clamp(-1.0, 1.0) };
        Self {
            vx: c(self.vx),
            yaw_rate: c(self.yaw_rate),
            vz_up: c(self.vz_up),
        }
    }
}

/// Anything that turns an observation into an action.
pub trait Guidance {
    /// Decides the next action.
    fn decide(&mut self, obs: &obs::Observation) -> Action;
    /// A short name for logs and summaries.
    fn name(&self) -> &str;
    /// The rate at which it wants to decide (a learned policy: the rate it was trained at);
    /// None: on every control decision.
    fn decision_hz(&self) -> Option<f32> {
        None
    }
}
