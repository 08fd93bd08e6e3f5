//! A small seeded run of every fuzz target: no panics, and the target still healthy. The long
//! campaign's figures are in docs/reliability.md.

use fuzz::targets::all;

#[test]
fn every_target_survives_a_seeded_run() {
    for mut t in all() {
        // The team server is paced by its socket; fewer inputs keep the test short.
        let n = if t.name() == "team-server" {
            4_000
        } else {
            20_000
        };
        let out = fuzz::campaign(t.as_mut(), n, 12345, |_| {});
        assert_eq!(out.tried, n);
        assert_eq!(
            out.panics,
            0,
            "{}: failing inputs {:?}",
            t.name(),
            out.failures
        );
        assert!(!out.unhealthy, "{} broke", t.name());
    }
}

#[test]
fn mutation_changes_inputs_and_stays_seeded() {
    let corpus = vec![vec![1u8, 2, 3, 4, 5, 6, 7, 8]];
    let mut a = world::rng::Rng::new(3);
    let mut b = world::rng::Rng::new(3);
    let mut changed = 0;
    for _ in 0..100 {
        let (mut x, mut y) = (corpus[0].clone(), corpus[0].clone());
        fuzz::mutate(&mut a, &mut x, &corpus);
        fuzz::mutate(&mut b, &mut y, &corpus);
        assert_eq!(x, y, "same seed, same mutation");
        changed += usize::from(x != corpus[0]);
    }
    assert!(changed > 80, "{changed} of 100 mutations changed the input");
}
