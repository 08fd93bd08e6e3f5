//! The trainer end to end, small: a few hundred TD3 steps against the lockstep SITL (losses
//! finite, buffer filled, curves, plot and checkpoint written, a resume that carries on), and
//! parity of the exported actor with the embedded inference that flies it, and of the batched
//! TD3 with the candle implementation it replaced.

use crate::reference::candle_td3::CandleTd3;
use flight::config::Config;
use policy::net::batch::Tape;
use policy::net::init::variant;
use policy::net::{normalise_row, INPUT_LEN};
use policy::{Action, Guidance};
use std::path::PathBuf;
use train::env::TrainEnv;
use train::learner::{guidance_from, normalisation};
use train::td3::{Replay, Td3, Td3Params, Transition};
use train::trainer::{
    export_actor, load_map, train, EnvSection, RunConfig, RunOptions, TrainConfig,
};
use world::rng::Rng;

fn maps(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../world/maps")
        .join(name)
}

fn params() -> Td3Params {
    Td3Params {
        gamma: 0.95,
        tau: 0.005,
        actor_lr: 1e-3,
        critic_lr: 1e-3,
        batch: 32,
        buffer: 2000,
        policy_delay: 2,
        target_noise: 0.2,
        noise_clip: 0.5,
        exploration_noise: 0.2,
    }
}

fn smoke_config() -> TrainConfig {
    TrainConfig {
        run: RunConfig {
            algo: "td3".into(),
            seed: 7,
            states: 400,
            envs: 2,
            chunk: 50,
            warmup_states: 100,
            updates_per_state: 1.0,
            validate_every: 200,
            validation_runs: 0,
            reward: "apf".into(),
            distance_per_metre: 2.0,
            arch: "dense".into(),
            use_previous_action: true,
            arenas: vec![maps("train_corridors.toml"), maps("train_platforms.toml")],
            validation_arena: maps("validation_arena.toml"),
            // All on, so the smoke run flies generated arenas with drawn vehicles too.
            generated_arenas: true,
            randomise: true,
            randomise_latency: true,
            moving_obstacles: 2,
            mover_pause_s: 5.0,
        },
        env: EnvSection {
            decision_hz: 10.0,
            max_steps: 100,
            clearance_m: 0.8,
            clearance_weight: 1.0,
            emergency_penalty: 0.5,
            progress_per_metre: 1.0,
        },
        td3: params(),
        sac: Default::default(),
        ppo: Default::default(),
        dqn: Default::default(),
        fuzzy: Default::default(),
        selection: None,
    }
}

/// Every other learner of `--algo` through the same loop on a tiny budget: it learns (finite
/// losses), is validated, and its `best/` loads into flight guidance (the DQN family's and the
/// rule base's with their action set) and flies a decision. The learners run side by side.
#[test]
fn every_learner_trains_validates_and_exports_a_flyable_policy() {
    let handles: Vec<_> = [
        ("sac", "dense"),
        ("ppo", "dense"),
        ("ddqn", "dense"),
        ("dueling", "dense"),
        ("d3qn", "dense"),
        ("fuzzy", "dense"),
        // The team-copy policy's MLP over the 37-d observation, among moving obstacles.
        ("td3", "mlp37"),
        ("sac", "mlp37"),
    ]
    .into_iter()
    .map(|(algo, arch)| std::thread::spawn(move || learner_smoke(algo, arch)))
    .collect();
    for h in handles {
        if let Err(e) = h.join() {
            std::panic::resume_unwind(e);
        }
    }
}

fn learner_smoke(algo: &str, arch: &str) {
    let flight = Config::bundled().expect("config");
    let mut cfg = smoke_config();
    cfg.run.algo = algo.into();
    cfg.run.arch = arch.into();
    // Fixed arenas and the nominal vehicle (the smoke run above covers the others); what is
    // checked here is each learner's path to `best/`.
    cfg.run.generated_arenas = false;
    cfg.run.randomise = false;
    cfg.run.randomise_latency = false;
    cfg.env.max_steps = 20;
    cfg.run.states = 200;
    cfg.run.chunk = 25;
    cfg.run.validate_every = 200;
    cfg.run.validation_runs = 1;
    cfg.sac.batch = 32;
    cfg.ppo.rollout = 50;
    cfg.ppo.minibatch = 25;
    cfg.ppo.epochs = 2;
    cfg.dqn.batch = 32;
    cfg.dqn.buffer = 500;
    cfg.check().expect("valid config");
    let out =
        std::env::temp_dir().join(format!("flight-train-{algo}-{arch}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let r = train(
        &cfg,
        &flight,
        &RunOptions {
            out: out.clone(),
            resume: false,
            progress: false,
            max_states: None,
            threads: 1,
        },
    )
    .unwrap_or_else(|e| panic!("{algo}: {e}"));
    assert_eq!(r.states, 200, "{algo}");
    assert!(r.updates > 0, "{algo}: no updates");
    assert!(r.last_losses.0.is_finite(), "{algo}: {:?}", r.last_losses);
    let discrete = !matches!(algo, "sac" | "ppo" | "td3");
    assert_eq!(
        r.last_losses.1.is_finite(),
        !discrete,
        "{algo}: the DQN family and the rule base have no policy loss, the others do: {:?}",
        r.last_losses
    );
    assert_eq!(r.validations.len(), 1, "{algo}");
    let loaded = policy::net::load(&out.join("best/manifest.json"))
        .unwrap_or_else(|e| panic!("{algo}: {e}"));
    assert_eq!(
        loaded.manifest.discrete_actions.is_some(),
        discrete,
        "{algo}"
    );
    assert_eq!(
        matches!(
            loaded.manifest.architecture,
            policy::net::manifest::Architecture::Mlp { input: 37, .. }
        ),
        arch == "mlp37",
        "{algo} {arch}"
    );
    let label = train::learner::Algo::parse(algo).expect("algo").label();
    assert!(
        loaded.manifest.provenance.trained_by.contains(label),
        "{algo}: {}",
        loaded.manifest.provenance.trained_by
    );
    let mut g = policy::net::PolicyGuidance::new(loaded).expect("flight guidance");
    let a = g.decide(&policy::obs::Observation::default()).to_array();
    assert!(
        a.iter().all(|x| x.is_finite() && x.abs() <= 1.0),
        "{algo}: {a:?}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_selection_set_may_not_draw_test_or_training_seeds() {
    let mut c = smoke_config();
    for (seed, ok) in [
        (2_000_000, true),
        (999_995, false),
        (1_000_500, false),
        (train::trainer::TRAIN_SEED_FLOOR - 3, false),
    ] {
        c.selection = Some(train::trainer::SelectionSection {
            generated: 10,
            seed,
            runs: 1,
        });
        assert_eq!(c.check().is_ok(), ok, "selection seed {seed}");
    }
}

#[test]
fn a_short_run_fills_the_buffer_with_finite_losses_and_resumes() {
    let cfg = smoke_config();
    cfg.check().expect("valid config");
    let flight = Config::bundled().expect("config");
    let out = std::env::temp_dir().join(format!("flight-train-smoke-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let opts = RunOptions {
        out: out.clone(),
        resume: false,
        progress: false,
        max_states: None,
        threads: 1,
    };
    let r = train(&cfg, &flight, &opts).expect("training runs");
    assert_eq!(r.states, 400);
    assert_eq!(r.replay_len, 400, "every state is in the buffer");
    assert!(r.updates > 100, "updates ran: {}", r.updates);
    assert!(
        r.last_losses.0.is_finite() && r.last_losses.1.is_finite(),
        "losses {:?}",
        r.last_losses
    );
    assert!(r.episodes > 0);
    let curve = std::fs::read_to_string(out.join("learning_curve.csv")).expect("curve");
    assert!(curve.lines().count() > 2, "{curve}");
    let png = std::fs::read(out.join("learning_curve.png")).expect("png");
    assert_eq!(&png[1..4], b"PNG");
    let first = std::fs::read(out.join("checkpoint.safetensors")).expect("checkpoint");

    // Seeded: the same run again gives the same networks, bit for bit.
    let again = out.join("again");
    let r_again = train(
        &cfg,
        &flight,
        &RunOptions {
            out: again.clone(),
            ..opts.clone()
        },
    )
    .expect("second run");
    assert_eq!(r_again.updates, r.updates);
    let second = std::fs::read(again.join("checkpoint.safetensors")).expect("checkpoint");
    assert!(first == second, "same seed, different networks");

    // Resume: carries on from 400 states with the saved networks and counters.
    let mut more = cfg.clone();
    more.run.states = 600;
    let r2 = train(
        &more,
        &flight,
        &RunOptions {
            resume: true,
            ..opts.clone()
        },
    )
    .expect("resumes");
    assert_eq!(r2.states, 600);
    assert!(r2.updates > r.updates, "{} then {}", r.updates, r2.updates);
    assert!(r2.last_losses.0.is_finite());
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_resume_refuses_a_checkpoint_of_another_reward() {
    let cfg = smoke_config();
    let flight = Config::bundled().expect("config");
    let out = std::env::temp_dir().join(format!("flight-train-mismatch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    std::fs::create_dir_all(&out).expect("dir");
    std::fs::write(
        out.join("checkpoint.json"),
        r#"{"states":10,"episodes":1,"updates":1,"seed":1,"reward":"distance","arch":"dense","best":null,"wall_s":1.0}"#,
    )
    .expect("write");
    let e = train(
        &cfg,
        &flight,
        &RunOptions {
            out: out.clone(),
            resume: true,
            progress: false,
            max_states: None,
            threads: 1,
        },
    )
    .expect_err("mismatch");
    assert!(e.to_string().contains("distance"), "{e}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn exported_actor_matches_the_embedded_inference() {
    for name in ["dense", "default"] {
        exported_actor_matches(name);
    }
}

fn exported_actor_matches(name: &str) {
    let arch = variant(name).expect("variant");
    let mut rng = Rng::new(3);
    let td3 = Td3::new(&arch, params(), &mut rng).expect("td3");
    let norm = normalisation(true);
    let (manifest, bytes) = export_actor(&td3, &arch, &norm, 10.0, "parity test").expect("export");
    let mut flying = guidance_from(&manifest, &bytes).expect("the loader takes it");
    // Real observations from the lockstep SITL.
    let flight = Config::bundled().expect("config");
    let cfg = smoke_config();
    let world = load_map(&cfg.run.validation_arena).expect("map");
    let mut env = TrainEnv::new(world, 0, cfg.env_config(&flight), 5).expect("env");
    env.set_goal([9.0, 1.0, -1.5]);
    let mut rows = Vec::new();
    let mut ours = Vec::new();
    for i in 0..24 {
        let obs = env.observation().clone();
        let mut row = vec![0.0; INPUT_LEN];
        normalise_row(&norm, &obs, &mut row);
        rows.extend_from_slice(&row);
        ours.push(flying.decide(&obs).to_array());
        let turn = if i % 2 == 0 { 0.5 } else { -0.3 };
        env.step(Action {
            vx: 0.6,
            yaw_rate: turn,
            vz_up: 0.1,
        });
    }
    // The batched forward pass that trains against the single-sample one that flies.
    let mut tape = Tape::default();
    let theirs: Vec<&[f32]> = td3
        .actor
        .forward(&rows, None, &mut tape)
        .chunks_exact(3)
        .collect();
    let mut worst = 0.0f32;
    for (a, b) in ours.iter().zip(&theirs) {
        for k in 0..3 {
            worst = worst.max((a[k] - b[k]).abs());
        }
    }
    assert!(worst < 1e-5, "{name}: largest difference {worst}");
    // Not a degenerate comparison: the outputs vary with the observation.
    assert!(ours.iter().any(|a| (a[0] - ours[0][0]).abs() > 1e-4));
}

#[test]
fn the_bundled_policy_flies_the_default_arena_route_in_lockstep() {
    let flight = Config::bundled().expect("config");
    let cfg = smoke_config();
    let mut env = cfg.env_config(&flight);
    env.max_steps = 400;
    // The default arena as it is: the smoke config's moving obstacles are for training.
    env.moving_obstacles = 0;
    let loaded = policy::net::bundled().expect("bundled");
    let mut g = policy::net::PolicyGuidance::new(loaded).expect("guidance");
    let world = world::World::default_arena();
    let score = train::validate::run_once(&world, env, &mut g, 1, false).expect("run");
    assert_eq!(score.goals, 5, "{score}: {:?}", score.failures);
    assert_eq!(score.collisions, 0, "{score}");
}

#[test]
fn batched_td3_follows_candle_td3_update_for_update() {
    let arch = variant("dense").expect("variant");
    let p = Td3Params {
        batch: 64,
        ..params()
    };
    // A seed gives both the same networks.
    let mut ours = Td3::new(&arch, p, &mut Rng::new(11)).expect("td3");
    let mut theirs = CandleTd3::new(&arch, p, &mut Rng::new(11)).expect("candle");
    let mut replay = Replay::new(500, policy::net::INPUT_LEN);
    let mut fill = Rng::new(5);
    for i in 0..500 {
        let obs: Vec<f32> = (0..INPUT_LEN)
            .map(|_| fill.uniform(-1.0, 1.0) as f32)
            .collect();
        let next: Vec<f32> = obs.iter().map(|v| v * 0.9 + 0.05).collect();
        replay.push(&Transition {
            obs: &obs,
            action: [
                fill.uniform(-1.0, 1.0) as f32,
                fill.uniform(-1.0, 1.0) as f32,
                fill.uniform(-1.0, 1.0) as f32,
            ],
            reward: fill.uniform(-2.0, 1.0) as f32,
            next_obs: &next,
            terminal: i % 40 == 0,
        });
    }
    let (mut ra, mut rb) = (Rng::new(3), Rng::new(3));
    let mut actor_losses = 0;
    for step in 0..12 {
        let a = ours.update(&replay, &mut ra);
        let b = theirs.update(&replay, &mut rb).expect("candle update");
        let close = |x: f32, y: f32| (x - y).abs() <= 1e-3 * (1.0 + y.abs());
        assert!(
            close(a.critic, b.critic),
            "step {step}: critic loss {} vs {}",
            a.critic,
            b.critic
        );
        assert_eq!(a.actor.is_some(), b.actor.is_some(), "same delayed steps");
        if let (Some(x), Some(y)) = (a.actor, b.actor) {
            assert!(close(x, y), "step {step}: actor loss {x} vs {y}");
            actor_losses += 1;
        }
    }
    assert_eq!(actor_losses, 6);
    // After the updates the actors still agree, and both have moved from where they started.
    let start = Td3::new(&arch, p, &mut Rng::new(11)).expect("td3");
    let theirs_w = theirs.actor.export().expect("export");
    let mut worst = 0.0f32;
    let mut moved = 0.0f32;
    for ((name, _, w), (_, _, w0)) in ours.actor.export().iter().zip(start.actor.export()) {
        let (_, _, c) = theirs_w
            .iter()
            .find(|(n, _, _)| n == name)
            .expect("same tensor names");
        for ((x, y), z) in w.iter().zip(c).zip(&w0) {
            worst = worst.max((x - y).abs());
            moved = moved.max((x - z).abs());
        }
    }
    assert!(moved > 1e-3, "the actor learned nothing: {moved}");
    assert!(worst < 1e-4, "actors differ by {worst} after 12 updates");
}

/// `train/config/train.toml` says its learner tables are the defaults an absent table takes.
#[test]
fn the_committed_config_spells_out_the_learners_defaults() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/train.toml");
    let c = TrainConfig::from_file(&path).expect("the committed config");
    assert_eq!(c.run.algo, "td3");
    assert_eq!(c.sac, train::sac::SacParams::default());
    assert_eq!(c.ppo, train::ppo::PpoParams::default());
    assert_eq!(c.dqn, train::dqn::DqnParams::default());
    assert_eq!(c.fuzzy, train::fuzzy::FuzzyParams::default());
    let mut bad = c.clone();
    bad.run.algo = "a2c".into();
    assert!(bad.check().is_err());
    let mut bad = c.clone();
    bad.dqn.n_step = 0;
    assert!(bad.check().is_err());
    // A count that would allocate without bound is refused before anything is built.
    assert_eq!(c.run.moving_obstacles, 0);
    let mut bad = c;
    bad.run.moving_obstacles = 1_000_000_000;
    assert!(bad.check().is_err());
    // The moving-obstacles configuration differs from the committed one in that count only.
    let movers =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/moving_obstacles.toml");
    let m = TrainConfig::from_file(&movers).expect("the moving-obstacles config");
    let committed = TrainConfig::from_file(&path).expect("the committed config");
    assert_eq!(m.run.moving_obstacles, 3);
    let mut same = m.clone();
    same.run.moving_obstacles = 0;
    assert_eq!(same, committed);
    // The team-copy policy's config: the moving-obstacles one over the mlp37 observation,
    // its movers hovering at times.
    let mlp = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("config/mlp37.toml");
    let mlp = TrainConfig::from_file(&mlp).expect("the mlp37 config");
    assert_eq!(mlp.run.arch, "mlp37");
    assert_eq!(m.run.mover_pause_s, 0.0);
    assert!(mlp.run.mover_pause_s > 0.0);
    let mut same = mlp.clone();
    same.run.arch = m.run.arch.clone();
    same.run.mover_pause_s = 0.0;
    assert_eq!(same, m);
    let mut bad = mlp.clone();
    bad.run.mover_pause_s = f64::NAN;
    assert!(bad.check().is_err());
    // An mlp trains with TD3 or SAC; the others keep the three-branch rows and refuse it.
    let arch = variant("mlp37").expect("mlp37");
    for algo in ["td3", "sac", "ppo", "ddqn", "fuzzy"] {
        let mut c = mlp.clone();
        c.run.algo = algo.into();
        let built = train::trainer::build_learner(&c, &arch, &mut Rng::new(1));
        assert_eq!(built.is_ok(), algo == "td3" || algo == "sac", "{algo}");
    }
}

/// Every learner's checkpoint (`Learner::state`) restores into a fresh learner of the same kind
/// exactly: the same tensors back, the same exported policy, the same next behaviour's policy.
#[test]
fn every_learner_checkpoint_round_trips() {
    let arch = variant("dense").expect("dense");
    for algo in ["td3", "sac", "ppo", "ddqn", "dueling", "d3qn", "fuzzy"] {
        let mut cfg = smoke_config();
        cfg.run.algo = algo.into();
        cfg.sac.batch = 8;
        cfg.dqn.batch = 8;
        cfg.ppo.rollout = 16;
        cfg.ppo.minibatch = 8;
        cfg.td3.batch = 8;
        let mut rng = Rng::new(21);
        let mut a = train::trainer::build_learner(&cfg, &arch, &mut rng).expect("learner");
        let mut c = train::learner::Chunk {
            sigma: [0.3; 3],
            ..Default::default()
        };
        let set = train::dqn::action_set();
        for i in 0..32 {
            let row: Vec<f32> = (0..INPUT_LEN)
                .map(|k| ((i * 5 + k) % 11) as f32 / 11.0)
                .collect();
            c.obs.extend_from_slice(&row);
            c.next.extend_from_slice(&row);
            c.action.push(set[i % set.len()]);
            c.raw.push(set[i % set.len()]);
            c.mean.push([0.0; 3]);
            c.reward.push((i % 3) as f32 - 1.0);
            c.terminal.push(i % 9 == 8);
            c.ended.push(i % 9 == 8);
        }
        a.ingest(&c);
        a.learn(6, &mut rng);
        let state = a.state();
        let mut b = train::trainer::build_learner(&cfg, &arch, &mut Rng::new(99)).expect("b");
        let get = |n: &str| {
            state
                .iter()
                .find(|(k, _, _)| k == n)
                .map(|(_, _, v)| v.clone())
        };
        b.restore(a.updates(), &get)
            .unwrap_or_else(|e| panic!("{algo}: {e}"));
        assert_eq!(b.updates(), a.updates(), "{algo}");
        assert!(b.state() == state, "{algo}: restored state differs");
        let info = train::learner::ExportInfo {
            arch: arch.clone(),
            norm: normalisation(true),
            decision_hz: 10.0,
            trained_by: "test".into(),
        };
        let (ma, wa) = a.export(&info).expect("export a");
        let (mb, wb) = b.export(&info).expect("export b");
        assert_eq!(ma, mb, "{algo}");
        assert!(wa == wb, "{algo}: exported weights differ");
        // A checkpoint missing a tensor is refused, naming it.
        let short = |n: &str| if n == state[0].0 { None } else { get(n) };
        assert!(b.restore(1, &short).is_err(), "{algo}");
    }
}

/// The committed team policy (`policy/weights/mlp37_td3`, `sar train --config
/// train/config/mlp37.toml`) flies a team: three copies on a team layout in lockstep, each
/// seeing the others as moving obstacles, do every task without touching anything, and the
/// two survivors of a failure still do the most urgent one.
#[test]
fn the_committed_team_policy_flies_a_team_layout() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let loaded = policy::net::load(&root.join("policy/weights/mlp37_td3/manifest.json"))
        .expect("the committed team policy");
    let flight = Config::bundled().expect("config");
    // As `sar team-copy` flies it: its default episode settings.
    let cfg = TrainConfig::from_file(&root.join("train/config/train.toml")).expect("config");
    let env = train::env::EnvConfig {
        reward: train::reward::RewardKind::Distance { per_metre: 0.0 },
        ..cfg.env_config(&flight)
    };
    let make = || policy::net::PolicyGuidance::new(loaded.clone()).expect("flyable");
    let tc = train::team_copy::TeamCopyConfig::default();
    let calm = train::team_copy::episode(5_000_000, env, tc, false, &make).expect("episode");
    assert!(calm.all_reached && calm.collisions == 0, "{calm:?}");
    let hurt = train::team_copy::episode(5_000_001, env, tc, true, &make).expect("episode");
    assert!(hurt.failed.is_some(), "{hurt:?}");
    assert!(hurt.priority_reached && hurt.collisions == 0, "{hurt:?}");
}
