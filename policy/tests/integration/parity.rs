//! Parity: our folded, allocation-free inference against candle running the same tensors with
//! batch norm applied explicitly; and the loader's refusals.

use crate::common::candle_ref::CandleNet;
use policy::net::init::{manifest_for, random_tensors, to_safetensors, variant};
use policy::net::{from_parts, LoadError, Network};
use std::path::Path;

fn inputs(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) % 1000) as f32 / 500.0 - 1.0
        })
        .collect()
}

fn load(name: &str, seed: u64) -> (policy::net::LoadedPolicy, CandleNet) {
    let arch = variant(name).expect("variant");
    let tensors = random_tensors(&arch, seed);
    let bytes = to_safetensors(&tensors).expect("serialise");
    let manifest = manifest_for(arch.clone(), "w.safetensors", "parity test");
    let loaded = from_parts(manifest, &bytes, Path::new("test.json")).expect("load");
    (loaded, CandleNet::new(&arch, &tensors).expect("candle"))
}

#[test]
fn every_variant_matches_candle_to_1e5() {
    for name in ["default", "paper", "dense", "mlp37"] {
        for seed in 1..4u64 {
            let (loaded, reference) = load(name, seed);
            match loaded.network {
                Network::SarActor(mut net) => {
                    let [nd, nl, ns] = net.input_lens();
                    for k in 0..3u32 {
                        let (d, l, s) = (inputs(nd, k), inputs(nl, k + 10), inputs(ns, k + 20));
                        let ours = net.forward(&d, &l, &s);
                        let theirs = reference.actor(&d, &l, &s).expect("candle forward");
                        for i in 0..3 {
                            assert!(
                                (ours[i] - theirs[i]).abs() <= 1e-5,
                                "{name} seed {seed}: {ours:?} vs {theirs:?}"
                            );
                        }
                    }
                }
                Network::Mlp(mut net) => {
                    let (n_in, n_out) = net.dims();
                    let x = inputs(n_in, seed as u32);
                    let mut ours = vec![0.0; n_out];
                    net.forward(&x, &mut ours);
                    let theirs = reference.mlp(&x).expect("candle mlp");
                    for i in 0..n_out {
                        assert!(
                            (ours[i] - theirs[i]).abs() <= 1e-5,
                            "{name}: {ours:?} vs {theirs:?}"
                        );
                    }
                }
                Network::Fuzzy(_) => panic!("{name}: not a network variant"),
            }
        }
    }
}

#[test]
fn same_inputs_same_outputs() {
    let (loaded, _) = load("default", 9);
    let Network::SarActor(mut net) = loaded.network else {
        panic!("actor")
    };
    let [nd, nl, ns] = net.input_lens();
    let (d, l, s) = (inputs(nd, 1), inputs(nl, 2), inputs(ns, 3));
    let a = net.forward(&d, &l, &s);
    let _ = net.forward(&inputs(nd, 5), &l, &s);
    assert_eq!(
        a,
        net.forward(&d, &l, &s),
        "no state carried between decisions"
    );
}

#[test]
fn loader_refuses_bad_weights_with_clear_errors() {
    let arch = variant("default").expect("variant");
    let manifest = manifest_for(arch.clone(), "w.safetensors", "test");
    let good = random_tensors(&arch, 1);
    let path = Path::new("m.json");
    // Missing tensor.
    let missing: Vec<_> = good
        .iter()
        .filter(|t| t.0 != "fusion.fc2.weight")
        .cloned()
        .collect();
    let e = from_parts(
        manifest.clone(),
        &to_safetensors(&missing).expect("ser"),
        path,
    )
    .expect_err("missing");
    assert!(
        matches!(&e, LoadError::MissingTensor(n) if n == "fusion.fc2.weight"),
        "{e}"
    );
    // Wrong shape.
    let mut wrong = good.clone();
    let i = wrong
        .iter()
        .position(|t| t.0 == "head.weight")
        .expect("head");
    let n_in = wrong[i].1[1];
    wrong[i].1 = vec![4, n_in];
    wrong[i].2.extend(std::iter::repeat_n(0.0, n_in));
    let e = from_parts(
        manifest.clone(),
        &to_safetensors(&wrong).expect("ser"),
        path,
    )
    .expect_err("shape");
    assert!(
        e.to_string().contains("head.weight") && e.to_string().contains("shape"),
        "{e}"
    );
    // NaN.
    let mut nan = good.clone();
    nan[0].2[0] = f32::NAN;
    let e =
        from_parts(manifest.clone(), &to_safetensors(&nan).expect("ser"), path).expect_err("nan");
    assert!(matches!(e, LoadError::NonFinite(_)), "{e}");
    // Unknown version.
    let mut m2 = manifest.clone();
    m2.version = 99;
    let e = from_parts(m2, &to_safetensors(&good).expect("ser"), path).expect_err("version");
    assert!(matches!(e, LoadError::Version { found: 99 }), "{e}");
    // Not safetensors at all.
    let e = from_parts(manifest, b"garbage", path).expect_err("garbage");
    assert!(matches!(e, LoadError::Weights(_)), "{e}");
}

#[test]
fn the_bundled_trained_policy_loads_and_decides() {
    let loaded = policy::net::bundled().expect("committed weights load");
    assert!(
        loaded.manifest.provenance.trained_by.contains("TD3"),
        "{:?}",
        loaded.manifest.provenance
    );
    // Its checkpoint was chosen on the selection set, which the provenance names.
    assert!(loaded.manifest.provenance.validation.contains("goals"));
    assert!(loaded
        .manifest
        .provenance
        .validation
        .contains("selection set"));
    let mut g = policy::net::PolicyGuidance::new(loaded).expect("fits the observation");
    let mut obs = policy::obs::Observation::default();
    obs.state[0] = 4.0;
    let a = policy::Guidance::decide(&mut g, &obs);
    assert!(a.to_array().iter().all(|v| v.is_finite() && v.abs() <= 1.0));
    // Goal ahead in open space: it flies forward.
    assert!(a.vx > 0.3, "{a:?}");
}
