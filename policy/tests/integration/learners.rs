//! The other learners' committed policies (`policy/weights/learners`, written by
//! `sar train --algo ...`, docs/training.md) load through the flight loader and decide: the
//! continuous actors an action in range, the discrete ones (the DQN family, the fuzzy rule
//! base) always an entry of their action set, and the greedy choice changes with the goal.

use policy::net::{load, PolicyGuidance};
use policy::obs::Observation;
use policy::Guidance;
use std::path::Path;

const LEARNERS: [(&str, &str, bool); 6] = [
    ("sac", "SAC", false),
    ("ppo", "PPO", false),
    ("ddqn", "DDQN", true),
    ("dueling", "DUELING", true),
    ("d3qn", "D3QN", true),
    ("fuzzy", "FUZZY", true),
];

#[test]
fn every_committed_learner_policy_flies() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/learners");
    for (dir, label, discrete) in LEARNERS {
        let loaded =
            load(&root.join(dir).join("manifest.json")).unwrap_or_else(|e| panic!("{dir}: {e}"));
        let m = loaded.manifest.clone();
        assert!(
            m.provenance.trained_by.contains(label),
            "{dir}: {}",
            m.provenance.trained_by
        );
        assert_eq!(m.discrete_actions.is_some(), discrete, "{dir}");
        let mut g = PolicyGuidance::new(loaded).unwrap_or_else(|e| panic!("{dir}: {e}"));
        let mut seen = Vec::new();
        for bearing in [-2.0f32, -0.7, 0.0, 0.7, 2.0] {
            let mut o = Observation::default();
            o.state[0] = 4.0;
            o.state[1] = bearing;
            o.state[3] = 1.5;
            let a = g.decide(&o).to_array();
            assert!(
                a.iter().all(|x| x.is_finite() && x.abs() <= 1.0),
                "{dir}: {a:?}"
            );
            if let Some(set) = &m.discrete_actions {
                assert!(set.contains(&a), "{dir}: {a:?} is not in the action set");
            }
            seen.push(a);
        }
        // A goal far to the left and one far to the right are not flown the same way.
        assert_ne!(seen[0], seen[4], "{dir}: the goal's side changes nothing");
    }
}
