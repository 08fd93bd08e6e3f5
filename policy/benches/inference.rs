//! Per-decision inference latency: our embedded kernels against candle on the same weights,
//! one core, batch 1; and the memory the loaded policy holds.
//!
//! Run: `cargo bench -p policy --bench inference`. Results go in docs/benchmarks.md.

#[path = "../tests/integration/common/candle_ref.rs"]
mod candle_ref;

use policy::net::init::{manifest_for, random_tensors, to_safetensors, variant};
use policy::net::{from_parts, Network};
use std::path::Path;
use std::time::Instant;

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

fn main() {
    // One core for both implementations: pin the process and keep candle's pool at one thread.
    std::env::set_var("RAYON_NUM_THREADS", "1");
    // SAFETY: cpu_set_t is plain data; we pass its size and a valid pointer.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        libc::CPU_SET(0, &mut set);
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set);
    }
    for name in ["default", "dense", "paper"] {
        let arch = variant(name).expect("variant");
        let tensors = random_tensors(&arch, 1);
        let bytes = to_safetensors(&tensors).expect("serialise");
        let loaded = from_parts(
            manifest_for(arch.clone(), "w", "bench"),
            &bytes,
            Path::new("bench"),
        )
        .expect("load");
        let mem = loaded.memory_bytes;
        let Network::SarActor(mut net) = loaded.network else {
            unreachable!()
        };
        let reference = candle_ref::CandleNet::new(&arch, &tensors).expect("candle");
        let [nd, nl, ns] = net.input_lens();
        let d: Vec<f32> = (0..nd).map(|i| (i % 97) as f32 / 97.0).collect();
        let l: Vec<f32> = (0..nl).map(|i| (i % 13) as f32 / 13.0).collect();
        let s: Vec<f32> = (0..ns).map(|i| i as f32 / 10.0).collect();
        let runs = if name == "paper" { 300 } else { 3000 };
        for _ in 0..runs / 10 {
            std::hint::black_box(net.forward(&d, &l, &s));
            std::hint::black_box(reference.actor(&d, &l, &s).expect("candle"));
        }
        let mut ours = Vec::with_capacity(runs);
        let mut theirs = Vec::with_capacity(runs);
        // Interleaved, so machine noise hits both alike.
        for _ in 0..runs {
            let t = Instant::now();
            std::hint::black_box(net.forward(&d, &l, &s));
            ours.push(t.elapsed().as_secs_f64() * 1e6);
            let t = Instant::now();
            std::hint::black_box(reference.actor(&d, &l, &s).expect("candle"));
            theirs.push(t.elapsed().as_secs_f64() * 1e6);
        }
        let (om, op) = (pct(&mut ours, 0.5), pct(&mut ours, 0.99));
        let (cm, cp) = (pct(&mut theirs, 0.5), pct(&mut theirs, 0.99));
        println!(
            "{name:>8}: ours median {om:.1} us p99 {op:.1} us | candle median {cm:.1} us p99 {cp:.1} us | candle/ours {:.2}x (median) | loaded policy {:.1} KiB, {} weight tensors",
            cm / om,
            mem as f64 / 1024.0,
            tensors.len()
        );
    }
}
