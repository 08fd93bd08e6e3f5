//! TD3 update cost: one update (batch 128 sampled from a filled replay buffer, both critics,
//! the delayed actor step and the target updates every second update) of the `dense` networks,
//! on one core: the trainer's batched learner (`train::td3`, over `policy::net::batch`) and the
//! candle implementation it replaced (`tests/reference`), in the same process, alternating;
//! then the batched update with the convolution actor (`default` variant).
//!
//! Run: `cargo bench -p train --bench td3_update`. Results go in docs/benchmarks.md.

#[path = "../tests/integration/reference/mod.rs"]
mod reference;

use policy::net::init::variant;
use policy::net::INPUT_LEN;
use reference::candle_td3::CandleTd3;
use std::time::Instant;
use train::td3::{Replay, Td3, Td3Params, Transition};
use world::rng::Rng;

const ROUNDS: usize = 8;
const PER_ROUND: usize = 100;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // candle's matrix products on one thread: what "one core" means for both.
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
    let mut replay = Replay::new(params.buffer, policy::net::INPUT_LEN);
    let mut fill = Rng::new(9);
    for i in 0..params.buffer {
        let row: Vec<f32> = (0..INPUT_LEN)
            .map(|_| fill.uniform(-1.0, 1.0) as f32)
            .collect();
        replay.push(&Transition {
            obs: &row,
            action: [0.1, -0.2, (i % 3) as f32 / 3.0],
            reward: fill.uniform(-1.0, 1.0) as f32,
            next_obs: &row,
            terminal: i % 50 == 0,
        });
    }
    let mut ours = Td3::new(&arch, params, &mut Rng::new(1)).expect("td3");
    let mut theirs = CandleTd3::new(&arch, params, &mut Rng::new(1)).expect("candle td3");
    let (mut rng_a, mut rng_b) = (Rng::new(2), Rng::new(2));
    for _ in 0..20 {
        ours.update(&replay, &mut rng_a);
        theirs.update(&replay, &mut rng_b).expect("update");
    }
    let (mut a_us, mut b_us) = (Vec::new(), Vec::new());
    // Alternate in rounds so that both see the same machine noise.
    for _ in 0..ROUNDS {
        for _ in 0..PER_ROUND {
            let t = Instant::now();
            ours.update(&replay, &mut rng_a);
            a_us.push(t.elapsed().as_secs_f64() * 1e6);
        }
        for _ in 0..PER_ROUND / 4 {
            let t = Instant::now();
            theirs.update(&replay, &mut rng_b).expect("update");
            b_us.push(t.elapsed().as_secs_f64() * 1e6);
        }
    }
    let (a, b) = (median(&mut a_us), median(&mut b_us));
    println!(
        "td3 update, batch {}, dense networks, one thread ({} / {} updates):",
        params.batch,
        a_us.len(),
        b_us.len()
    );
    println!(
        "  batched (policy::net::batch): median {a:.0} us, p90 {:.0} us, {:.0} updates/s",
        a_us[a_us.len() * 9 / 10],
        1e6 / a
    );
    println!(
        "  candle:                       median {b:.0} us, p90 {:.0} us, {:.0} updates/s",
        b_us[b_us.len() * 9 / 10],
        1e6 / b
    );
    println!("  candle / batched: {:.1}x", b / a);
    // The convolution actor (`default` variant, dense critics), ours only: candle's TD3 here
    // is the dense one.
    let conv = variant("default").expect("default variant");
    let mut c = Td3::new(&conv, params, &mut Rng::new(1)).expect("conv td3");
    for _ in 0..10 {
        c.update(&replay, &mut rng_a);
    }
    let mut c_us = Vec::new();
    for _ in 0..ROUNDS * PER_ROUND / 4 {
        let t = Instant::now();
        c.update(&replay, &mut rng_a);
        c_us.push(t.elapsed().as_secs_f64() * 1e6);
    }
    let cm = median(&mut c_us);
    println!(
        "  batched, convolution actor (default variant, dense critics): median {cm:.0} us, p90 {:.0} us, {:.1}x the dense update",
        c_us[c_us.len() * 9 / 10],
        cm / a
    );
}
