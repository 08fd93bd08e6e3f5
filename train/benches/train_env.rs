//! Training environment throughput: decisions per second of `train::env::TrainEnv`
//! (10 Hz decisions, so each is 0.1 s of simulated flight: 40 physics steps, the sensors due
//! in them, the estimator, the observation builder and the safety layer), with the APF
//! controller choosing the actions. One environment on one core.
//!
//! Run: `cargo bench -p train --bench train_env`. Results go in docs/benchmarks.md.

use flight::config::Config;
use policy::apf::{ApfGuidance, ApfParams};
use policy::Guidance;
use std::time::Instant;
use train::env::{EnvConfig, TrainEnv};
use train::reward::RewardKind;
use world::World;

fn main() {
    let c = Config::bundled().expect("bundled config");
    let config = EnvConfig {
        decision_hz: 10.0,
        max_steps: 150,
        goal_tolerance_m: 0.3,
        goal_height_tolerance_m: 0.25,
        takeoff_height_m: 1.5,
        reward: RewardKind::ApfReference(ApfParams::default()),
        limits: c.limits,
        safety: c.safety,
        altitude: c.altitude,
        shaping: train::reward::Shaping::default(),
        moving_obstacles: 0,
        mover_pause_s: 0.0,
    };
    let world = World::default_arena();
    let t = Instant::now();
    let mut env = TrainEnv::new(world, 0, config, 1).expect("env");
    let reset_s = t.elapsed().as_secs_f64();
    let mut apf = ApfGuidance {
        params: ApfParams::default(),
    };
    // Up and down the west corridor until 2000 decisions are done.
    let goals = [[8.0, 1.1, -1.5], [2.0, 1.1, -1.5]];
    let mut per_decision_us = Vec::with_capacity(2000);
    let mut episodes = 0;
    let start = Instant::now();
    while per_decision_us.len() < 2000 {
        env.set_goal(goals[episodes % 2]);
        episodes += 1;
        loop {
            let a = apf.decide(env.observation());
            let t = Instant::now();
            let s = env.step(a);
            per_decision_us.push(t.elapsed().as_secs_f64() * 1e6);
            if s.outcome.is_some() || per_decision_us.len() >= 2000 {
                break;
            }
        }
    }
    let wall = start.elapsed().as_secs_f64();
    per_decision_us.sort_by(f64::total_cmp);
    let pct = |p: f64| per_decision_us[((per_decision_us.len() - 1) as f64 * p).round() as usize];
    println!(
        "train_env: {} decisions in {} episodes, {:.2} s wall: {:.0} decisions/s ({:.1} x real time)",
        per_decision_us.len(),
        episodes,
        wall,
        per_decision_us.len() as f64 / wall,
        per_decision_us.len() as f64 * 0.1 / wall
    );
    println!(
        "per decision: median {:.0} us, p99 {:.0} us; new environment (take-off included): {:.2} s",
        pct(0.5),
        pct(0.99),
        reset_s
    );
}
