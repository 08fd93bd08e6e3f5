//! TD3 update cost: one update (batch sampled from a filled replay buffer, both critics, the
//! delayed actor step and the target updates every second update) of the `dense` networks
//! the trainer trains, on the CPU through candle, one thread.
//!
//! Run: `cargo bench -p train --bench td3_update`. Results go in docs/benchmarks.md.

use policy::net::init::variant;
use policy::net::INPUT_LEN;
use std::time::Instant;
use train::td3::{Replay, Td3, Td3Params, Transition};
use world::rng::Rng;

fn main() {
    // As `sar train` runs it: candle on one thread (the other core steps environments).
    std::env::set_var("RAYON_NUM_THREADS", "1");
    let arch = variant("dense").expect("dense variant");
    let params = Td3Params {
        gamma: 0.95,
        tau: 0.005,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        batch: 128,
        buffer: 10_000,
        policy_delay: 2,
        target_noise: 0.2,
        noise_clip: 0.5,
        exploration_noise: 0.2,
    };
    let mut rng = Rng::new(1);
    let mut td3 = Td3::new(&arch, params, &mut rng).expect("td3");
    let mut replay = Replay::new(params.buffer);
    let row: Vec<f32> = (0..INPUT_LEN).map(|i| (i % 7) as f32 / 7.0).collect();
    for i in 0..params.buffer {
        replay.push(&Transition {
            obs: &row,
            action: [0.1, -0.2, (i % 3) as f32 / 3.0],
            reward: 0.5,
            next_obs: &row,
            terminal: i % 50 == 0,
        });
    }
    for _ in 0..20 {
        td3.update(&replay, &mut rng).expect("update");
    }
    let mut us = Vec::new();
    for _ in 0..400 {
        let t = Instant::now();
        td3.update(&replay, &mut rng).expect("update");
        us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    us.sort_by(f64::total_cmp);
    let median = us[us.len() / 2];
    println!(
        "td3 update (batch {}, dense networks): median {:.0} us, p90 {:.0} us, {:.0} updates/s",
        params.batch,
        median,
        us[us.len() * 9 / 10],
        1e6 / median
    );
}
