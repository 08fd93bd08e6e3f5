//! Team missions end to end: two vehicles in one SITL world (one process), each flown by its
//! own flight process, both taking legs from the allocation server over MAVLink on loopback
//! UDP. The server runs in this test process (the `team` library, the same code as
//! `team server`).

use crate::common::{check_mcap, flight_bin, summary, SAR};
use std::io::Read;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use team::alloc::Planned;
use team::dispatch::Dispatcher;
use team::server::{serve, ServerConfig, ServerEvent};
use team_link::graph::{GraphConfig, WaypointGraph};

fn map() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../world/maps/team_arena.toml")
}

fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("flight-team-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("temp dir");
    d
}

type Events = Arc<Mutex<Vec<(f64, ServerEvent)>>>;

/// One team mission at a time: two at once (four flight processes, two SITLs rendering four
/// vehicles' sensors, unoptimised test builds) starve a 2-core CI machine until the sensor
/// streams go stale, the vehicles hover, and a mission runs past its deadline (seen in CI:
/// a lone vehicle's five tasks took over 240 s).
static ONE_MISSION: Mutex<()> = Mutex::new(());

fn one_mission() -> std::sync::MutexGuard<'static, ()> {
    // A test that failed while holding it poisons it; the next may still run.
    ONE_MISSION.lock().unwrap_or_else(|e| e.into_inner())
}

/// The server on an ephemeral loopback port, in its own thread; returns when it finishes.
fn start_server(
    ids: Vec<u8>,
    sync_landing: bool,
) -> (
    SocketAddr,
    Events,
    std::thread::JoinHandle<Option<Dispatcher>>,
) {
    let world = world::World::from_file(&map()).expect("map");
    let g = WaypointGraph::from_world(&world, &GraphConfig::default(), 1.5).expect("graph");
    let starts = g.starts();
    let plan = Planned::new(&g, &starts, &g.tasks()).expect("plan");
    let d = Dispatcher::new(g, starts, Box::new(plan), 1.0).with_sync_landing(sync_landing);
    let sock = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind");
    sock.set_nonblocking(true).expect("nonblocking");
    let addr = sock.local_addr().expect("addr");
    let events: Events = Arc::new(Mutex::new(Vec::new()));
    let ev = events.clone();
    let handle = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .ok()?;
        rt.block_on(async move {
            let sock = tokio::net::UdpSocket::from_std(sock).ok()?;
            let t0 = Instant::now();
            let config = ServerConfig {
                vehicles: ids,
                silence_timeout: Duration::from_secs(3),
                startup_grace: Duration::from_secs(30),
                signing: None,
            };
            let run = serve(sock, d, config, move |e| {
                if let Ok(mut v) = ev.lock() {
                    v.push((t0.elapsed().as_secs_f64(), e));
                }
            });
            tokio::time::timeout(Duration::from_secs(200), run)
                .await
                .ok()?
                .ok()
        })
    });
    (addr, events, handle)
}

/// Two stand-in vehicles in the team arena, with `extra` options for the SITL.
fn sitl(instance: u8, extra: &[&str]) -> Child {
    Command::new(SAR)
        .args([
            "sitl",
            "--instance",
            &instance.to_string(),
            "--vehicles",
            "2",
            "--map",
        ])
        .arg(map())
        .args(extra)
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn sitl")
}

fn flight(id: u8, server: SocketAddr, dir: &Path) -> Child {
    Command::new(flight_bin())
        .args(["run", "--system-id", &id.to_string(), "--map"])
        .arg(map())
        .args(["--team-server", &server.to_string(), "--log-dir"])
        .arg(dir.join(format!("v{id}")))
        .arg("--summary-json")
        .arg(dir.join(format!("v{id}.json")))
        .stdout(Stdio::piped())
        // To a file, not a pipe: nobody reads a pipe until the process ends, and a full one
        // would stall the flight process mid-mission.
        .stderr(err_file(dir, id))
        .spawn()
        .expect("spawn flight")
}

fn err_file(dir: &Path, id: u8) -> std::fs::File {
    std::fs::File::create(dir.join(format!("v{id}.err"))).expect("stderr file")
}

/// The last lines a flight process wrote on stderr, for a failure message.
fn err_tail(dir: &Path, id: u8) -> String {
    let text = std::fs::read_to_string(dir.join(format!("v{id}.err"))).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(40)..].join("\n")
}

fn wait(mut c: Child, limit: Duration) -> (bool, String) {
    let start = Instant::now();
    while start.elapsed() < limit {
        if let Ok(Some(status)) = c.try_wait() {
            let mut out = String::new();
            if let Some(mut s) = c.stdout.take() {
                let _ = s.read_to_string(&mut out);
            }
            return (status.success(), out);
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let _ = c.kill();
    let _ = c.wait();
    (false, "ran past its deadline".into())
}

/// Stops the SITL and returns what it said on stderr (crashes, closest approach).
fn stop_sitl(mut s: Child) -> String {
    if let Ok(pid) = i32::try_from(s.id()) {
        // SAFETY: signalling our own child.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
        }
    }
    let _ = s.wait();
    let mut err = String::new();
    if let Some(mut e) = s.stderr.take() {
        let _ = e.read_to_string(&mut err);
    }
    err
}

/// Closest approach between the vehicles, from the SITL's stop lines.
fn closest(sitl_err: &str) -> f64 {
    sitl_err
        .lines()
        .filter_map(|l| l.split("closest team-mate ").nth(1))
        .filter_map(|r| r.trim_end_matches(" m").parse::<f64>().ok())
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn two_vehicles_share_the_tasks_fly_home_and_land_together() {
    let _one = one_mission();
    let dir = temp_dir("two");
    let (addr, events, server) = start_server(vec![57, 58], true);
    let world = sitl(56, &[]);
    std::thread::sleep(Duration::from_millis(500));
    let (a, b) = (flight(57, addr, &dir), flight(58, addr, &dir));
    let (ok_a, out_a) = wait(a, Duration::from_secs(200));
    let (ok_b, out_b) = wait(b, Duration::from_secs(200));
    let d = server.join().expect("server thread");
    let sitl_err = stop_sitl(world);
    assert!(
        ok_a && ok_b,
        "{out_a}\n{}\n{out_b}\n{}\n{sitl_err}",
        err_tail(&dir, 57),
        err_tail(&dir, 58)
    );
    let d = d.expect("server finished");
    let mut done = d.done().to_vec();
    done.sort_unstable();
    assert_eq!(done, d.graph().tasks(), "every task once");
    assert!(sitl_err.matches(", 0 crash(es)").count() == 2, "{sitl_err}");
    let c = closest(&sitl_err);
    assert!(
        c.is_finite() && c > 1.0,
        "closest approach {c} m\n{sitl_err}"
    );
    let (sa, sb) = (
        summary(&dir.join("v57.json")),
        summary(&dir.join("v58.json")),
    );
    let goals = |s: &serde_json::Value| s["goals_reached"].as_u64().expect("goals");
    assert_eq!(goals(&sa) + goals(&sb), 5);
    assert!(goals(&sa) > 0 && goals(&sb) > 0, "both worked");
    // Synchronised delivery: landed within a second of each other.
    let t = |s: &serde_json::Value| s["touchdown_monotonic_ns"].as_u64().expect("touchdown");
    let gap_s = t(&sa).abs_diff(t(&sb)) as f64 * 1e-9;
    assert!(gap_s < 1.0, "touch-downs {gap_s} s apart");
    let ev = events.lock().map(|v| v.clone()).unwrap_or_default();
    assert!(ev.iter().any(|(_, e)| *e == ServerEvent::Land(57)));
    assert!(ev.iter().any(|(_, e)| *e == ServerEvent::Land(58)));
    // Each vehicle's log replays with the legs it took, bit for bit (issue 15), and reads in
    // the independent reader on one clock (a leg once came stamped by the wall clock).
    for s in [&sa, &sb] {
        let log = s["log_path"].as_str().expect("log path");
        let report = check_mcap(log, &["--min-duration", "10"]);
        let duration_s = report["duration_s"].as_f64().expect("duration");
        assert!(duration_s < 300.0, "log spans {duration_s} s");
        // The team-mate's relayed state, one record per guiding decision (10 s or more at
        // 50 Hz), decoded by the independent reader like every message.
        let mates = report["counts"]["/team/mates"].as_u64().unwrap_or(0);
        assert!(mates > 500, "/team/mates records: {mates}");
        let out = Command::new(flight_bin())
            .args(["replay", log])
            .output()
            .expect("replay");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success() && text.contains("every setpoint equals the recorded one"),
            "{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            !text.contains("goals reached: none"),
            "legs replayed: {text}"
        );
    }
}

#[test]
fn a_vehicle_whose_flight_process_dies_leaves_its_task_to_the_other() {
    let _one = one_mission();
    let dir = temp_dir("failure");
    // Instances 56 and 58 (two vehicles each): none 10, 30 or 40 from an instance another test
    // of this binary flies (PX4's GCS port of instance i, 14550 + i, is the offboard port of
    // instance i + 10 and the SITL port of instance i - 30; 60 and 63 were 30 from the
    // mission tests' 30, 31 and 34).
    let (addr, events, server) = start_server(vec![59, 60], false);
    // The estimate exact: the vehicle whose companion dies is landed in place by the
    // autopilot's own failsafe (hold, then land) on its own estimate; with the stand-in's
    // PX4 SIH-like one (a GNSS EKF's wander, no vision fused) it drifted into the arena on the
    // way down once. That is the autopilot's failsafe, not the team layer this test is about.
    let world = sitl(58, &["--estimate", "exact"]);
    std::thread::sleep(Duration::from_millis(500));
    let a = flight(59, addr, &dir);
    let mut b = flight(60, addr, &dir);
    // Kill vehicle 60's flight process 3 s into its first leg.
    let start = Instant::now();
    let first_leg = loop {
        let ev = events.lock().map(|v| v.clone()).unwrap_or_default();
        if let Some((t, ServerEvent::Leg(_, Some(task), _))) = ev
            .iter()
            .find(|(_, e)| matches!(e, ServerEvent::Leg(60, Some(_), _)))
        {
            break (*t, *task);
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "no leg for 60: {ev:?}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    std::thread::sleep(Duration::from_secs(3));
    let _ = b.kill();
    let _ = b.wait();
    let (ok_a, out_a) = wait(a, Duration::from_secs(240));
    let d = server.join().expect("server thread");
    let sitl_err = stop_sitl(world);
    let ev = events.lock().map(|v| v.clone()).unwrap_or_default();
    assert!(
        ok_a,
        "{out_a}\n{}\n{sitl_err}\nserver events: {ev:?}",
        err_tail(&dir, 59)
    );
    let d = d.expect("server finished");
    assert!(
        ev.iter()
            .any(|(_, e)| *e == ServerEvent::Failed(60, "silent")),
        "{ev:?}"
    );
    let mut done = d.done().to_vec();
    done.sort_unstable();
    assert_eq!(done, d.graph().tasks(), "every task done, the lost one too");
    // The task 60 held when it died was completed by 59 (it is in `done`, and 60 never
    // reported it).
    let reached_by_65 = ev
        .iter()
        .filter(|(t, e)| *e == ServerEvent::Reached(60) && *t > first_leg.0)
        .count();
    assert_eq!(reached_by_65, 0, "{ev:?}");
    assert!(d.done().contains(&first_leg.1));
    assert_eq!(sitl_err.matches(", 0 crash(es)").count(), 2, "{sitl_err}");
}
