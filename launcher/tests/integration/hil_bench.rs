//! The hardware-in-the-loop bench on two hosts (issue 29): the SITL and `relay out` on the
//! desk, `relay in` and the flight process on the vehicle, each host a network namespace
//! with its own mount namespace (its own `/dev/shm` and iceoryx2 directory, so no shared
//! memory crosses), joined by a veth pair. MAVLink and Zenoh cross the veth; nothing else.
//!
//! Needs root (namespaces, mounts); where they are refused the tests say so and skip.

use crate::common::{
    flight_bin, json_line, python, script, temp_dir, wait_with_deadline, SAR, SHORT_MAP,
};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::Duration;

/// The relay binary, beside the launcher in the target directory.
fn relay_bin() -> PathBuf {
    workspace_bin("relay")
}

/// A binary of the workspace, beside the flight binary (`cargo test --workspace` builds it).
fn workspace_bin(name: &str) -> PathBuf {
    let bin = flight_bin().with_file_name(name);
    assert!(
        bin.is_file(),
        "{} is missing: cargo test --workspace builds it",
        bin.display()
    );
    bin
}

/// Hosts on this machine: a hub (the desk, or the ground station) and leaves (vehicles), each
/// a network namespace `<tag><host>` with a persistent mount namespace whose `/dev/shm` and
/// `/tmp/iceoryx2` are its own, each leaf on a veth pair to the hub (its default route).
struct Bench {
    tag: String,
    mnt: PathBuf,
    hub: char,
    /// Each leaf, its address and the hub's address on its veth.
    leaves: Vec<(char, String, String)>,
    /// The desk's and the (first) vehicle's addresses.
    desk: String,
    vehicle: String,
}

fn sh(cmd: &str) -> Result<(), String> {
    let out = Command::new("sh")
        .args(["-c", cmd])
        .output()
        .map_err(|e| e.to_string())?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!(
            "`{cmd}`: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ))
    }
}

impl Bench {
    /// The desk `d` and the vehicle `v` on subnet `10.77.<net>.0/24` (the test's own hosts:
    /// nothing outside the namespaces has these addresses); Err says why it cannot here.
    fn new(tag: &str, net: u8) -> Result<Self, String> {
        Self::star(tag, 'd', &['v'], net)
    }

    /// Hub `hub` and leaves `leaves`, leaf `i` on subnet `10.77.<net + i>.0/24` (hub `.1`,
    /// leaf `.2`); each leaf reaches the hub's every address through its veth.
    fn star(tag: &str, hub: char, leaves: &[char], net: u8) -> Result<Self, String> {
        let mnt = PathBuf::from(format!("/run/sar-bench-{tag}-{}", std::process::id()));
        let leaves: Vec<(char, String, String)> = leaves
            .iter()
            .zip(net..)
            .map(|(&h, n)| (h, format!("10.77.{n}.2"), format!("10.77.{n}.1")))
            .collect();
        let b = Self {
            tag: tag.into(),
            mnt,
            hub,
            desk: leaves[0].2.clone(),
            vehicle: leaves[0].1.clone(),
            leaves,
        };
        b.set_up().inspect_err(|_| b.tear_down())?;
        Ok(b)
    }

    fn ns(&self, host: char) -> String {
        format!("{}{host}", self.tag)
    }

    fn hosts(&self) -> Vec<char> {
        std::iter::once(self.hub)
            .chain(self.leaves.iter().map(|l| l.0))
            .collect()
    }

    fn set_up(&self) -> Result<(), String> {
        let m = self.mnt.display();
        let hosts = self.hosts();
        // A private mount point holds the mount namespaces open.
        let files: Vec<String> = hosts.iter().map(|h| format!("{m}/{h}")).collect();
        sh(&format!(
            "mkdir -p {m} && mount --bind {m} {m} && mount --make-private {m} && touch {}",
            files.join(" ")
        ))?;
        for host in &hosts {
            sh(&format!(
                "unshare --mount={m}/{host} --propagation private sh -c \
                 'mount -t tmpfs tmpfs /dev/shm && mkdir -p /tmp/iceoryx2 && mount -t tmpfs tmpfs /tmp/iceoryx2'"
            ))?;
        }
        for host in &hosts {
            let ns = self.ns(*host);
            // A run that was killed may have left it (the names are this test's own).
            let _ = sh(&format!("ip netns del {ns} 2>/dev/null; true"));
            sh(&format!("ip netns add {ns} && ip -n {ns} link set lo up"))?;
        }
        let g = self.ns(self.hub);
        for (leaf, addr, hub_addr) in &self.leaves {
            let v = self.ns(*leaf);
            sh(&format!(
                "ip link add {g}{leaf} type veth peer name {v}0 && \
                 ip link set {g}{leaf} netns {g} && ip link set {v}0 netns {v} && \
                 ip -n {g} addr add {hub_addr}/24 dev {g}{leaf} && ip -n {v} addr add {addr}/24 dev {v}0 && \
                 ip -n {g} link set {g}{leaf} up && ip -n {v} link set {v}0 up && \
                 ip -n {v} route add default via {hub_addr}"
            ))?;
        }
        Ok(())
    }

    fn tear_down(&self) {
        let m = self.mnt.display();
        let mut cmd = String::new();
        for host in self.hosts() {
            cmd += &format!("ip netns del {} ; umount {m}/{host} ; ", self.ns(host));
        }
        let _ = sh(&format!("{cmd}umount {m} ; rm -rf {m}"));
    }

    /// `program args` on `host`: in its network and mount namespaces.
    fn command(&self, host: char, program: &Path) -> Command {
        let mut c = Command::new("nsenter");
        c.arg(format!("--net=/run/netns/{}", self.ns(host)))
            .arg(format!("--mount={}/{host}", self.mnt.display()))
            .arg("--")
            .arg(program);
        c
    }
}

impl Drop for Bench {
    fn drop(&mut self) {
        self.tear_down();
    }
}

/// A bench, or the reason it cannot be built here (printed, so a skip is never silent).
fn bench_or_skip(tag: &str, net: u8) -> Option<Bench> {
    or_skip(Bench::new(tag, net))
}

fn or_skip(b: Result<Bench, String>) -> Option<Bench> {
    match b {
        Ok(b) => Some(b),
        Err(why) => {
            eprintln!(
                "SKIPPED: the two-host bench needs network and mount namespaces (root): {why}"
            );
            None
        }
    }
}

/// The bundled flight config with the MAVLink link on the vehicle's veth address.
fn vehicle_config(dir: &Path, vehicle: &str) -> PathBuf {
    vehicle_config_of(dir, vehicle, 1)
}

/// ... for system id `id` (PX4 instance `id - 1`: its port is 14540 + `id - 1`).
fn vehicle_config_of(dir: &Path, vehicle: &str, id: u8) -> PathBuf {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../flight/config/default.toml"),
    )
    .expect("bundled config");
    let (line, id_line) = ("mavlink_url = \"udpin:127.0.0.1:14540\"", "system_id = 1\n");
    assert!(
        text.contains(line) && text.contains(id_line),
        "the bundled config's link moved"
    );
    let p = dir.join(format!("vehicle{id}.toml"));
    let port = 14540 + u16::from(id) - 1;
    std::fs::write(
        &p,
        text.replace(line, &format!("mavlink_url = \"udpin:{vehicle}:{port}\""))
            .replace(id_line, &format!("system_id = {id}\n")),
    )
    .expect("write config");
    p
}

/// The bench's shared key: user and password (the peer with the key passes them).
const KEY_USER: &str = "bench";
const KEY_PASSWORD: &str = "9f2c4e7a1b3d5f60718293a4b5c6d7e8";

/// A key file for the link, mode 600.
fn key_file(dir: &Path) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join("relay.key");
    std::fs::write(&p, format!("{KEY_USER}:{KEY_PASSWORD}\n")).expect("key");
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).expect("chmod");
    p
}

struct Desk {
    sitl: Child,
    relay: Child,
}

/// Starts the desk: the SITL (its links on the desk's address, sending to the vehicle's)
/// and `relay out` listening on the veth.
fn start_desk(b: &Bench, dir: &Path, key: &Path, map: Option<&Path>) -> Desk {
    let mut sitl = b.command('d', Path::new(SAR));
    sitl.args(["sitl", "--host", &b.desk, "--partner", &b.vehicle])
        .arg("--truth-log")
        .arg(dir.join("truth.csv"));
    if let Some(m) = map {
        sitl.arg("--map").arg(m);
    }
    let sitl = sitl
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(dir.join("sitl.err")).expect("log"))
        .spawn()
        .expect("sitl");
    let relay = b
        .command('d', &relay_bin())
        .args(["out", "--listen", &format!("tcp/{}:7447", b.desk)])
        .arg("--key")
        .arg(key)
        .arg("--stats-json")
        .arg(dir.join("relay_out.json"))
        .stdout(std::fs::File::create(dir.join("relay_out.txt")).expect("log"))
        .stderr(Stdio::piped())
        .spawn()
        .expect("relay out");
    Desk { sitl, relay }
}

/// `relay in` on the vehicle, connecting to the desk.
fn start_relay_in(b: &Bench, dir: &Path, key: &Path) -> Child {
    b.command('v', &relay_bin())
        .args(["in", "--connect", &format!("tcp/{}:7447", b.desk)])
        .arg("--key")
        .arg(key)
        .arg("--stats-json")
        .arg(dir.join("relay_in.json"))
        .stdout(std::fs::File::create(dir.join("relay_in.txt")).expect("log"))
        .stderr(Stdio::piped())
        .spawn()
        .expect("relay in")
}

/// The flight process on the vehicle.
fn fly(b: &Bench, dir: &Path, config: &Path, map: Option<&Path>) -> Child {
    let mut c = b.command('v', &flight_bin());
    c.arg("run")
        .arg("--config")
        .arg(config)
        .arg("--log-dir")
        .arg(dir)
        .arg("--summary-json")
        .arg(dir.join("summary.json"));
    if let Some(m) = map {
        c.arg("--map").arg(m);
    }
    c.stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("flight")
}

fn stop(mut c: Child) -> Output {
    // SIGTERM, so the relay prints and writes its counts.
    let _ = Command::new("kill")
        .args(["-TERM", &c.id().to_string()])
        .status();
    wait_with_deadline_or_kill(&mut c)
}

fn wait_with_deadline_or_kill(c: &mut Child) -> Output {
    for _ in 0..100 {
        if let Ok(Some(_)) = c.try_wait() {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = c.kill();
    let mut out = Output {
        status: c.wait().expect("wait"),
        stdout: Vec::new(),
        stderr: Vec::new(),
    };
    if let Some(mut e) = c.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_end(&mut out.stderr);
    }
    out
}

fn summary(dir: &Path) -> serde_json::Value {
    crate::common::summary(&dir.join("summary.json"))
}

fn relay_stats(dir: &Path, side: &str) -> serde_json::Value {
    let p = dir.join(format!("relay_{side}.json"));
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).expect("relay json")
}

#[test]
fn the_default_mission_flies_across_two_hosts_through_the_relay() {
    let Some(b) = bench_or_skip("sarhb", 1) else {
        return;
    };
    let dir = temp_dir("hil-bench");
    let key = key_file(&dir);
    let config = vehicle_config(&dir, &b.vehicle);
    // The flight process's host has no SITL: without the relay it would see no sensor at all.
    let desk = start_desk(&b, &dir, &key, None);
    let relay_in = start_relay_in(&b, &dir, &key);
    // An independent Zenoh peer (Zenoh's Python binding) on the desk, with the key, reads the
    // relayed streams in the documented layout; one without the key sees nothing.
    let peer = |with_key: bool| {
        let mut c = b.command('d', Path::new(&python()));
        c.arg(script("zenoh_subscribe.py")).args([
            "--connect",
            &format!("tcp/{}:7447", b.desk),
            "--seconds",
            "4",
        ]);
        if with_key {
            c.args(["--user", KEY_USER, "--password", KEY_PASSWORD]);
        }
        c.stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("python peer")
    };
    std::thread::sleep(Duration::from_secs(2));
    let keyed = peer(true);
    let keyless = peer(false);
    let flight = fly(&b, &dir, &config, None);
    let read = |c: Child| {
        let out = wait_with_deadline(c, Duration::from_secs(60));
        let text = String::from_utf8_lossy(&out.stdout).to_string();
        assert!(
            out.status.success(),
            "peer: {text}\n{}",
            String::from_utf8_lossy(&out.stderr)
        );
        json_line(&text, "zenoh_subscribe.py")
    };
    let keyed = read(keyed);
    let keyless = read(keyless);
    let out = wait_with_deadline(flight, Duration::from_secs(400));
    let relay_in = stop(relay_in);
    let relay_out = stop(desk.relay);
    let _ = stop(desk.sitl);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "mission across the bench failed ({}):\n{stdout}\n{stderr}\nrelay in: {}\nrelay out: {}",
        out.status,
        String::from_utf8_lossy(&relay_in.stderr),
        String::from_utf8_lossy(&relay_out.stderr),
    );
    let s = summary(&dir);
    assert_eq!(s["goal_count"], 5, "{s}");
    assert_eq!(s["goals_reached"], 5, "{s}");
    assert_eq!(s["collisions"], 0, "{s}");
    assert_eq!(s["landed_disarmed"], true, "{s}");
    assert_eq!(s["rejected"], serde_json::json!([0, 0, 0, 0, 0, 0]), "{s}");

    // The relays' own counts: every stream crossed, sequence numbers kept, nothing refused.
    let (si, so) = (relay_stats(&dir, "in"), relay_stats(&dir, "out"));
    for side in [&si, &so] {
        for st in side["streams"].as_array().expect("streams") {
            let name = st["stream"].as_str().unwrap_or("?");
            assert_eq!(st["refused"], 0, "{name}: {side}");
            assert!(
                st["forwarded"].as_u64().unwrap_or(0) > 100,
                "{name}: {side}"
            );
        }
    }
    let imu_in = &si["streams"][0];
    assert_eq!(imu_in["stream"], "imu");
    assert!(
        imu_in["latency_p99_us"].as_u64().is_some(),
        "stamp to hand-over measured: {si}"
    );
    eprintln!(
        "relay in:\n{}",
        String::from_utf8_lossy(&std::fs::read(dir.join("relay_in.txt")).unwrap_or_default())
    );

    // The independent peer: samples of each stream in the documented layout, in order.
    assert_eq!(keyed["opened"], true, "{keyed}");
    for stream in ["imu", "scan", "depth_forward", "depth_down", "slam_pose"] {
        let st = &keyed["streams"][stream];
        assert!(st["count"].as_u64().unwrap_or(0) > 10, "{stream}: {keyed}");
        assert_eq!(st["errors"], serde_json::json!([]), "{stream}: {keyed}");
        assert_eq!(st["steps_back"], 0, "{stream}: {keyed}");
        assert_eq!(st["stamps_back"], 0, "{stream}: {keyed}");
    }
    let g = keyed["streams"]["imu"]["first"]["accel_norm"]
        .as_f64()
        .expect("accel");
    assert!((g - 9.81).abs() < 1.0, "specific force about 1 g: {g}");
    let pixels = keyed["streams"]["depth_forward"]["first"]["pixels"].as_u64();
    assert!(pixels.is_some_and(|p| p > 0 && p <= 96 * 72), "{keyed}");
    // Without the key: refused at the handshake, or connected to nothing; no sample either way.
    let none = keyless["streams"].as_object().map_or(0, |m| {
        m.values().map(|s| s["count"].as_u64().unwrap_or(0)).sum()
    });
    assert_eq!(none, 0, "a peer without the key saw samples: {keyless}");
}

#[test]
fn a_relay_killed_mid_flight_leaves_the_vehicle_hovering_then_landed() {
    let Some(b) = bench_or_skip("sarhk", 2) else {
        return;
    };
    let dir = temp_dir("hil-bench-kill");
    let key = key_file(&dir);
    let config = vehicle_config(&dir, &b.vehicle);
    // Open floor, one goal 8 m ahead: blind, the vehicle drifts as the autopilot's own
    // estimate lets it (the stand-in's EKF2 model: 0.16 m/s, correlated over 5 s), 1.8 m over
    // the hover and the landing in a run on the default map, where a wall 1 m away was hit.
    // Nothing on board can see that drift once every sensor is gone; what this test holds
    // the flight process to is the failsafe: hover, land, a readable log.
    let map = dir.join("open.toml");
    std::fs::write(&map, SHORT_MAP.replace("2.0, 0.0, 1.5", "8.0, 0.0, 1.5")).expect("map");
    let desk = start_desk(&b, &dir, &key, Some(&map));
    let mut relay_in = start_relay_in(&b, &dir, &key);
    std::thread::sleep(Duration::from_secs(1));
    let flight = fly(&b, &dir, &config, Some(&map));
    // Into the leg (the take-off is over by about 10 s).
    std::thread::sleep(Duration::from_secs(14));
    let _ = relay_in.kill();
    let _ = relay_in.wait();
    let out = wait_with_deadline(flight, Duration::from_secs(200));
    let _ = stop(desk.relay);
    let _ = stop(desk.sitl);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        out.status.code(),
        Some(2),
        "a mission cut short is a failure\n{stderr}"
    );
    let s = summary(&dir);
    assert!(
        s["abort_reason"]
            .as_str()
            .is_some_and(|r| r.contains("sensors stale")),
        "{s}\n{stderr}"
    );
    assert!(
        s["degraded_decisions"].as_u64().is_some_and(|n| n > 20),
        "hovered first: {s}\n{stderr}"
    );
    assert!(stderr.contains("degraded: hovering"), "{stderr}");
    assert_eq!(s["landed_disarmed"], true, "{s}");
    assert_eq!(
        s["collisions"],
        0,
        "{s}\n{stderr}\nsitl: {}",
        std::fs::read_to_string(dir.join("sitl.err")).unwrap_or_default()
    );
    let report = crate::common::check_mcap(
        s["log_path"].as_str().expect("log"),
        &["--min-duration", "10"],
    );
    assert!(report["outcome"]
        .as_str()
        .is_some_and(|o| o.starts_with("failure")));
}

/// The default mission over an impaired link (5 ms delay, 20 ms jitter, 1 % of chunks held
/// a TCP retransmission timeout): `tests/py/impaired_link.py` between the relays, on the
/// vehicle's side. What the mission came to is printed (docs/hil_bench.md records it); what
/// is held is that the impairment never costs safety: no collision, landed and disarmed, no
/// sample refused.
#[test]
fn the_default_mission_over_an_impaired_link_stays_safe() {
    let Some(b) = bench_or_skip("sarhi", 3) else {
        return;
    };
    let dir = temp_dir("hil-bench-impaired");
    let key = key_file(&dir);
    let config = vehicle_config(&dir, &b.vehicle);
    let desk = start_desk(&b, &dir, &key, None);
    let proxy = b
        .command('v', Path::new(&python()))
        .arg(script("impaired_link.py"))
        .args([
            "--listen",
            "127.0.0.1:7448",
            "--to",
            &format!("{}:7447", b.desk),
        ])
        .args(["--delay-ms", "5", "--jitter-ms", "20", "--loss", "0.01"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("impaired link");
    std::thread::sleep(Duration::from_millis(500));
    let relay_in = b
        .command('v', &relay_bin())
        .args(["in", "--connect", "tcp/127.0.0.1:7448"])
        .arg("--key")
        .arg(&key)
        .arg("--stats-json")
        .arg(dir.join("relay_in.json"))
        .stdout(std::fs::File::create(dir.join("relay_in.txt")).expect("log"))
        .stderr(Stdio::piped())
        .spawn()
        .expect("relay in");
    std::thread::sleep(Duration::from_secs(1));
    let out = wait_with_deadline(fly(&b, &dir, &config, None), Duration::from_secs(400));
    let _ = stop(relay_in);
    let _ = stop(desk.relay);
    let _ = stop(desk.sitl);
    let proxy = {
        let _ = Command::new("kill")
            .args(["-TERM", &proxy.id().to_string()])
            .status();
        wait_with_deadline(proxy, Duration::from_secs(10))
    };
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    let s = summary(&dir);
    eprintln!(
        "impaired link: exit {:?}\n{stdout}\nlink: {}\nrelay in:\n{}",
        out.status.code(),
        String::from_utf8_lossy(&proxy.stdout).trim(),
        std::fs::read_to_string(dir.join("relay_in.txt")).unwrap_or_default()
    );
    assert_eq!(s["collisions"], 0, "{s}\n{stderr}");
    assert_eq!(s["landed_disarmed"], true, "{s}\n{stderr}");
    assert_eq!(s["rejected"], serde_json::json!([0, 0, 0, 0, 0, 0]), "{s}");
    let link = json_line(&String::from_utf8_lossy(&proxy.stdout), "impaired_link.py");
    assert!(
        link["down_lost"].as_u64().unwrap_or(0) > 0,
        "the link held some chunks back: {link}"
    );
}

/// Issue 29, item 4: a ground station that sees the fleet. Three hosts: the ground (the SITL
/// of both vehicles, the allocation server, the relay and `sar watch`) and two vehicles (each
/// its relay and its flight process). The sensors go out to each vehicle and each vehicle's
/// status comes back over the same relay; the team mission is flown, and the ground's view,
/// read by a Foxglove WebSocket client, showed both vehicles throughout.
#[test]
fn the_ground_station_sees_both_vehicles_of_a_team_mission_over_the_relay() {
    let Some(b) = or_skip(Bench::star("sarhf", 'g', &['a', 'b'], 4)) else {
        return;
    };
    let dir = temp_dir("hil-bench-fleet");
    let key = key_file(&dir);
    let map = Path::new(env!("CARGO_MANIFEST_DIR")).join("../world/maps/team_arena.toml");
    let ground = b.desk.clone();
    let vehicles: Vec<(char, u8, String)> = b
        .leaves
        .iter()
        .zip([61u8, 62])
        .map(|((h, addr, _), id)| (*h, id, addr.clone()))
        .collect();
    let partners: Vec<&str> = vehicles.iter().map(|v| v.2.as_str()).collect();
    let log = |name: &str| std::fs::File::create(dir.join(name)).expect("log");
    let sitl = b
        .command('g', Path::new(SAR))
        .args(["sitl", "--instance", "60", "--vehicles", "2", "--map"])
        .arg(&map)
        .args(["--host", &ground, "--partner", &partners.join(",")])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("sitl");
    let relay_ground = b
        .command('g', &relay_bin())
        .args(["out", "--system-id", "61,62", "--back", "status"])
        .args(["--listen", &format!("tcp/{ground}:7447"), "--key"])
        .arg(&key)
        .arg("--stats-json")
        .arg(dir.join("relay_ground.json"))
        .stdout(log("relay_ground.txt"))
        .stderr(log("relay_ground.err"))
        .spawn()
        .expect("relay on the ground");
    let server = b
        .command('g', &workspace_bin("team"))
        .args(["server", "--vehicles", "61,62", "--sync-landing", "--map"])
        .arg(&map)
        .args(["--listen", &format!("{ground}:14700")])
        .stdout(Stdio::null())
        .stderr(log("server.err"))
        .spawn()
        .expect("team server");
    let watch = b
        .command('g', Path::new(SAR))
        .args([
            "watch",
            "--vehicles",
            "61,62",
            "--live",
            "127.0.0.1:8771",
            "--map",
        ])
        .arg(&map)
        .arg("--summary-json")
        .arg(dir.join("watch.json"))
        .stdout(Stdio::null())
        .stderr(log("watch.err"))
        .spawn()
        .expect("sar watch");
    let live = b
        .command('g', Path::new(&python()))
        .arg(script("live_client.py"))
        .args(["ws://127.0.0.1:8771", "--topics", "/fleet/v61/pose"])
        .args([
            "/fleet/v62/pose",
            "/fleet",
            "--count",
            "50",
            "--timeout",
            "250",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("live client");
    let mut flights = Vec::new();
    let mut relays = Vec::new();
    for (host, id, addr) in &vehicles {
        relays.push(
            b.command(*host, &relay_bin())
                .args(["in", "--system-id", &id.to_string(), "--back", "status"])
                .args(["--connect", &format!("tcp/{ground}:7447"), "--key"])
                .arg(&key)
                .arg("--stats-json")
                .arg(dir.join(format!("relay_v{id}.json")))
                .stdout(log(&format!("relay_v{id}.txt")))
                .stderr(Stdio::piped())
                .spawn()
                .expect("relay on a vehicle"),
        );
        let config = vehicle_config_of(&dir, addr, *id);
        flights.push(
            b.command(*host, &flight_bin())
                .arg("run")
                .arg("--config")
                .arg(&config)
                .arg("--map")
                .arg(&map)
                .args(["--team-server", &format!("{ground}:14700"), "--log-dir"])
                .arg(dir.join(format!("v{id}")))
                .arg("--summary-json")
                .arg(dir.join(format!("v{id}.json")))
                .stdout(Stdio::piped())
                .stderr(log(&format!("v{id}.err")))
                .spawn()
                .expect("flight"),
        );
    }
    let outs: Vec<Output> = flights
        .into_iter()
        .map(|f| wait_with_deadline(f, Duration::from_secs(400)))
        .collect();
    let server = wait_with_deadline(server, Duration::from_secs(30));
    let live = wait_with_deadline(live, Duration::from_secs(30));
    let watch = stop(watch);
    for r in relays {
        let _ = stop(r);
    }
    let _ = stop(relay_ground);
    let sitl = stop(sitl);
    let sitl_err = String::from_utf8_lossy(&sitl.stderr);
    let read = |name: &str| std::fs::read_to_string(dir.join(name)).unwrap_or_default();
    for (out, (_, id, _)) in outs.iter().zip(&vehicles) {
        assert!(
            out.status.success(),
            "vehicle {id} ({}):\n{}\n{}\nserver: {}\nsitl: {sitl_err}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            read(&format!("v{id}.err")),
            read("server.err"),
        );
        let s = crate::common::summary(&dir.join(format!("v{id}.json")));
        assert_eq!(s["collisions"], 0, "{s}");
        assert_eq!(s["landed_disarmed"], true, "{s}");
    }
    assert!(server.status.success(), "server: {}", read("server.err"));
    assert_eq!(sitl_err.matches(", 0 crash(es)").count(), 2, "{sitl_err}");

    // What the ground saw, by its own account: both vehicles, all the way.
    assert!(watch.status.success(), "sar watch: {}", read("watch.err"));
    let seen: serde_json::Value = serde_json::from_str(&read("watch.json")).expect("watch summary");
    let fleet = seen["vehicles"].as_array().expect("vehicles");
    assert_eq!(fleet.len(), 2, "{seen}");
    for v in fleet {
        assert!(v["received"].as_u64().unwrap_or(0) > 300, "{v}");
        assert_eq!(v["rejected"], 0, "{v}");
        let phases: Vec<&str> = v["phases"]
            .as_array()
            .map(|p| p.iter().filter_map(|x| x.as_str()).collect())
            .unwrap_or_default();
        assert!(phases.contains(&"guiding"), "{v}");
        assert!(
            v["legs"].as_array().is_some_and(|l| !l.is_empty()),
            "legs from the server: {v}"
        );
        assert!(v["distance_m"].as_f64().unwrap_or(0.0) > 5.0, "{v}");
        // The last status: low over the floor, about to land or landed.
        let z = v["last"]["pos_ned_m"][2].as_f64().unwrap_or(-9.0);
        assert!(z > -0.8, "ended near the floor: {v}");
    }
    // ... and by an independent client of its live view (Foxglove's WebSocket protocol).
    let live_out = String::from_utf8_lossy(&live.stdout);
    assert!(
        live.status.success(),
        "live client: {live_out}\n{}",
        String::from_utf8_lossy(&live.stderr)
    );
    let report = json_line(&live_out, "live client");
    for t in ["/fleet/v61/pose", "/fleet/v62/pose"] {
        assert_eq!(
            report["first"][t]["type"], "foxglove.PoseInFrame",
            "{report}"
        );
    }
    assert_eq!(report["first"]["/fleet"]["type"], "foxglove.SceneUpdate");
    // The relays: each vehicle's status crossed to the ground, nothing refused.
    let ground_stats = relay_stats(&dir, "ground");
    let statuses: Vec<&serde_json::Value> = ground_stats["streams"]
        .as_array()
        .expect("streams")
        .iter()
        .filter(|s| s["stream"] == "status")
        .collect();
    assert_eq!(statuses.len(), 2, "{ground_stats}");
    for st in statuses {
        assert_eq!(st["direction"], "in", "{st}");
        assert_eq!(st["refused"], 0, "{st}");
        assert!(st["forwarded"].as_u64().unwrap_or(0) > 300, "{st}");
    }
}
