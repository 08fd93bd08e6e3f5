//! The targets: every boundary where bytes from outside come in.

use crate::Target;
use mavlink::dialects::common::MavMessage;
use mavlink::{MavlinkVersion, Message};
use mavlink_bridge::codec::{decode_datagram, DecodeStats, Encoder, StreamDecoder};
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose, Validate, VehicleStatus};
use perception::wire::Wire;
use std::path::{Path, PathBuf};
use world::rng::Rng;

/// Every target, by name.
pub fn all() -> Vec<Box<dyn Target>> {
    vec![
        Box::new(Decoder),
        Box::new(SitlEndpoint::new()),
        Box::new(TeamServer::new()),
        Box::new(Samples::default()),
        Box::new(Loaders::new()),
    ]
}

/// MAVLink message ids of the common dialect (those whose empty payload parses).
fn known_ids() -> Vec<u32> {
    (0..=u32::from(u16::MAX))
        .filter(|&id| MavMessage::parse(MavlinkVersion::V2, id, &[]).is_ok())
        .collect()
}

/// Valid frames: two of every message of the dialect with random payloads (re-encoded, so
/// the CRC is right), each from one of `senders` (system, component).
fn frame_corpus(rng: &mut Rng, senders: &[(u8, u8)]) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for id in known_ids() {
        for _ in 0..2 {
            let payload: Vec<u8> = (0..255).map(|_| rng.next_u64() as u8).collect();
            let Ok(msg) = MavMessage::parse(MavlinkVersion::V2, id, &payload) else {
                continue;
            };
            let mut f = Vec::new();
            let (sys, comp) = senders[(rng.next_u64() % senders.len() as u64) as usize];
            Encoder::new(sys, comp).encode(&msg, &mut f);
            out.push(f);
        }
    }
    out
}

/// Senders for the corpora of the vehicle-side targets: vehicles, broadcast, a ground
/// station and the allocation server.
const ANY_SENDER: &[(u8, u8)] = &[(1, 1), (2, 1), (0, 1), (250, 190), (255, 190)];

/// The bridge's decoders: one datagram, and the same bytes as a byte stream split in two.
pub struct Decoder;

impl Target for Decoder {
    fn name(&self) -> &'static str {
        "decoder"
    }
    fn corpus(&mut self, rng: &mut Rng) -> Vec<Vec<u8>> {
        frame_corpus(rng, ANY_SENDER)
    }
    fn run(&mut self, input: &[u8]) {
        let mut stats = DecodeStats::default();
        let mut n = 0u64;
        decode_datagram(input, &mut stats, |_| n += 1);
        let split = input
            .first()
            .map_or(0, |b| usize::from(*b) % (input.len() + 1));
        let mut s = StreamDecoder::new();
        s.push(&input[..split], |_| n += 1);
        s.push(&input[split..], |_| n += 1);
        std::hint::black_box(n);
    }
}

/// The SITL's MAVLink endpoint, with the simulation behind it (state carries over between
/// inputs, as on a long-running vehicle); the simulation steps every 64 inputs.
pub struct SitlEndpoint {
    sim: sitl::sim::Sim,
    endpoint: sitl::endpoint::Endpoint,
    n: u64,
}

impl SitlEndpoint {
    /// The default arena's vehicle, booted.
    pub fn new() -> Self {
        let sim = sitl::sim::Sim::new(
            world::World::default_arena(),
            sitl::sim::SimConfig {
                health_after_s: 0.0,
                ..sitl::sim::SimConfig::default()
            },
        );
        // The bundled arena always has a start pose; a failure here is a bug of the fuzzer.
        let sim = sim.unwrap_or_else(|e| panic!("the default arena's simulation: {e}"));
        Self {
            sim,
            endpoint: sitl::endpoint::Endpoint::new(
                1,
                &[sitl::endpoint::LinkKind::Onboard],
                sitl::commander::FlightMode::Hold,
            ),
            n: 0,
        }
    }
}

impl Default for SitlEndpoint {
    fn default() -> Self {
        Self::new()
    }
}

impl Target for SitlEndpoint {
    fn name(&self) -> &'static str {
        "sitl-endpoint"
    }
    fn corpus(&mut self, rng: &mut Rng) -> Vec<Vec<u8>> {
        frame_corpus(rng, ANY_SENDER)
    }
    fn run(&mut self, input: &[u8]) {
        self.endpoint.receive(0, input, &mut self.sim);
        self.n += 1;
        if self.n.is_multiple_of(64) {
            for _ in 0..4 {
                self.sim.step();
            }
            self.endpoint.tick(&mut self.sim);
            let mut buf = Vec::new();
            self.endpoint.take_outgoing(0, &mut buf, |_| {});
        }
    }
}

/// The allocation server, running on its own runtime thread on loopback; inputs are sent as
/// datagrams in the name of its vehicles. A panic in the server ends its task, which
/// [`Target::healthy`] reports.
pub struct TeamServer {
    socket: std::net::UdpSocket,
    server: std::net::SocketAddr,
    task: Option<std::thread::JoinHandle<bool>>,
    sent: u64,
}

impl TeamServer {
    /// Starts the server (default arena, vehicles 1 and 2, a long silence timeout so the
    /// mission stays open).
    pub fn new() -> Self {
        let listener = std::net::UdpSocket::bind("127.0.0.1:0")
            .unwrap_or_else(|e| panic!("a loopback socket for the server: {e}"));
        let server = listener
            .local_addr()
            .unwrap_or_else(|e| panic!("its address: {e}"));
        let task = std::thread::spawn(move || {
            let Ok(rt) = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            else {
                return false;
            };
            rt.block_on(async move {
                let Ok(sock) = listener
                    .set_nonblocking(true)
                    .and_then(|()| tokio::net::UdpSocket::from_std(listener))
                else {
                    return false;
                };
                let w = world::World::default_arena();
                let Ok(g) =
                    team_link::graph::WaypointGraph::from_world(&w, &Default::default(), 1.5)
                else {
                    return false;
                };
                let starts = g.starts();
                let n = starts.len().min(2);
                let d = team::dispatch::Dispatcher::new(
                    g,
                    starts[..n].to_vec(),
                    Box::new(team::alloc::Greedy),
                    1.0,
                );
                let config = team::server::ServerConfig {
                    vehicles: vec![1, 2][..n].to_vec(),
                    silence_timeout: std::time::Duration::from_secs(3600),
                    startup_grace: std::time::Duration::from_secs(3600),
                    signing: None,
                };
                // Runs until the process ends; a panic inside unwinds this thread.
                team::server::serve(sock, d, config, |_| {}).await.is_ok()
            })
        });
        let socket = std::net::UdpSocket::bind("127.0.0.1:0")
            .unwrap_or_else(|e| panic!("a loopback socket for the fuzzer: {e}"));
        Self {
            socket,
            server,
            task: Some(task),
            sent: 0,
        }
    }
}

impl Default for TeamServer {
    fn default() -> Self {
        Self::new()
    }
}

impl Target for TeamServer {
    fn name(&self) -> &'static str {
        "team-server"
    }
    fn corpus(&mut self, rng: &mut Rng) -> Vec<Vec<u8>> {
        // Every message of the dialect, as sent by one of the server's vehicles.
        frame_corpus(rng, &[(1, 191), (2, 191)])
    }
    fn run(&mut self, input: &[u8]) {
        let _ = self.socket.send_to(input, self.server);
        self.sent += 1;
        // Pace the sender so the server's socket buffer does not overflow and drop inputs.
        if self.sent.is_multiple_of(64) {
            std::thread::sleep(std::time::Duration::from_micros(500));
        }
    }
    fn healthy(&mut self) -> bool {
        // Give it the last datagrams, then see that its thread still runs.
        std::thread::sleep(std::time::Duration::from_millis(200));
        match &self.task {
            Some(t) if t.is_finished() => {
                let ok = self.task.take().map(|t| t.join().unwrap_or(false));
                ok == Some(true)
            }
            Some(_) => true,
            None => false,
        }
    }
}

/// Bytes as a sensor sample: the input cut or zero-padded to the layout's size, read as the
/// relay reads a sample off the network (`perception::wire`), so any bytes are a sample.
fn from_bytes<T: Wire>(bytes: &[u8]) -> T {
    // Bytes as they came: the relay's decoder refuses any other size, never panics.
    let exact = T::from_bytes(bytes);
    assert!(exact.is_ok() == (bytes.len() == T::SIZE), "size check");
    let mut buf = vec![0u8; T::SIZE];
    let n = bytes.len().min(buf.len());
    buf[..n].copy_from_slice(&bytes[..n]);
    T::from_bytes(&buf).expect("a buffer of the layout's size is a sample")
}

fn bytes_of<T: Wire>(v: &T) -> Vec<u8> {
    v.to_bytes()
}

/// Sensor samples of every type (the first byte picks it), validated as the control loop does;
/// those that pass go on through the estimator and the observation builder.
#[derive(Default)]
pub struct Samples {
    est: Option<flight::estimator::Estimator>,
    obs: policy::obs::Observation,
}

impl Target for Samples {
    fn name(&self) -> &'static str {
        "samples"
    }
    fn corpus(&mut self, rng: &mut Rng) -> Vec<Vec<u8>> {
        let mut c = Vec::new();
        for k in 0..8 {
            let header = perception::samples::SampleHeader {
                stamp_ns: 1_000_000 * (k + 1),
                seq: k,
            };
            let imu = ImuSample {
                header,
                accel_body_m_s2: [0.1, -0.2, -9.81],
                gyro_body_rad_s: [0.01, 0.0, -0.02],
            };
            let mut scan = LidarScan {
                header,
                angle_increment_rad: std::f32::consts::TAU / 72.0,
                range_min_m: 0.1,
                range_max_m: 12.0,
                count: 72,
                ..LidarScan::default()
            };
            for r in &mut scan.ranges_m[..72] {
                *r = rng.uniform(0.2, 12.0) as f32;
            }
            let mut depth = DepthImage {
                header,
                width: 32,
                height: 24,
                fx: 30.0,
                fy: 30.0,
                cx: 16.0,
                cy: 12.0,
                ..DepthImage::default()
            };
            for p in &mut depth.depth_mm[..32 * 24] {
                *p = (rng.next_u64() % 6000) as u16;
            }
            let pose = SlamPose {
                header,
                pos_ned_m: [1.0, 2.0, -1.5],
                q_ned_from_body: [1.0, 0.0, 0.0, 0.0],
                quality: 0.9,
            };
            let status = VehicleStatus {
                header,
                pos_ned_m: [1.0, 2.0, -1.5],
                target_ned_m: [3.0, 2.0, -1.5],
                goals_reached: 1,
                goal_count: 4,
                phase: 1,
                flags: perception::samples::STATUS_HAS_TARGET,
                ..VehicleStatus::default()
            };
            for (tag, bytes) in [
                (0u8, bytes_of(&imu)),
                (1, bytes_of(&scan)),
                (2, bytes_of(&depth)),
                // 3 is the team-mates' states (any bytes).
                (5, bytes_of(&pose)),
                (4, bytes_of(&status)),
            ] {
                let mut v = vec![tag];
                v.extend(bytes);
                c.push(v);
            }
        }
        c
    }
    fn run(&mut self, input: &[u8]) {
        let Some((&tag, rest)) = input.split_first() else {
            return;
        };
        let est = self
            .est
            .get_or_insert_with(|| flight::estimator::Estimator::new(Default::default()));
        match tag % 8 {
            0 => {
                let s: ImuSample = from_bytes(rest);
                if s.validate().is_ok() {
                    est.on_imu(&s);
                }
            }
            1 => {
                let s: LidarScan = from_bytes(rest);
                if s.validate().is_ok() {
                    let st = est.state();
                    policy::obs::build(
                        &st,
                        &policy::obs::GuidanceRef::default(),
                        Some(&s),
                        None,
                        policy::Action::default(),
                        &[],
                        &mut self.obs,
                    );
                }
            }
            2 => {
                let s: DepthImage = from_bytes(rest);
                if s.validate().is_ok() {
                    est.on_down_depth(&s);
                    let st = est.state();
                    policy::obs::build(
                        &st,
                        &policy::obs::GuidanceRef::default(),
                        None,
                        Some(&s),
                        policy::Action::default(),
                        &[],
                        &mut self.obs,
                    );
                }
            }
            // Team-mates' states come off the network: any floats, NaN and infinities too.
            3 => {
                let mut movers = [policy::obs::MoverNed::default(); 8];
                let f: Vec<f32> = rest
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect();
                let n = (f.len() / 6).min(movers.len());
                for (m, c) in movers.iter_mut().zip(f.chunks_exact(6)) {
                    m.pos_ned_m = [c[0], c[1], c[2]];
                    m.vel_ned_m_s = [c[3], c[4], c[5]];
                }
                let st = est.state();
                policy::obs::build(
                    &st,
                    &policy::obs::GuidanceRef::default(),
                    None,
                    None,
                    policy::Action::default(),
                    &movers[..n],
                    &mut self.obs,
                );
                let mut features = [0.0; policy::obs::MLP37_LEN];
                policy::obs::mlp37(&self.obs, &mut features);
                assert!(
                    features.iter().all(|x| x.is_finite()),
                    "mlp37 features must be finite: {features:?}"
                );
            }
            // A vehicle's status off the network (a ground station's relay): what passes
            // validation writes back to the same bytes.
            4 => {
                let s: VehicleStatus = from_bytes(rest);
                if s.validate().is_ok() {
                    let again = VehicleStatus::from_bytes(&s.to_bytes());
                    assert_eq!(again.ok(), Some(s), "status round trip");
                }
            }
            _ => {
                let s: SlamPose = from_bytes(rest);
                if s.validate().is_ok() {
                    est.on_pose(&s);
                }
            }
        }
        std::hint::black_box(est.altitude());
    }
}

/// The file loaders (the first byte picks one): map TOML, flight config TOML, policy manifest
/// JSON (with the bundled weights), safetensors weights (with the bundled manifest), the
/// same two for the learned allocator (each loaded network then makes one team run), and the
/// same two for the other learners' policies (`policy/weights/learners`: a discrete-action
/// Q-network and a fuzzy rule base; each loaded policy then decides once).
pub struct Loaders {
    files: Vec<(u8, PathBuf)>,
    manifest: Option<policy::net::manifest::Manifest>,
    weights: Vec<u8>,
    /// The other learners' manifests and weights, by the index the input's second byte picks.
    learners: Vec<(policy::net::manifest::Manifest, Vec<u8>)>,
    gat_manifest: Option<policy::gat::GatManifest>,
    gat_weights: Vec<u8>,
    layout: Option<team_link::graph::WaypointGraph>,
}

impl Loaders {
    /// The corpus is the project's own files, found from this crate's source directory.
    pub fn new() -> Self {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let mut files = Vec::new();
        if let Ok(d) = std::fs::read_dir(root.join("world/maps")) {
            for e in d.flatten() {
                if e.path().extension().is_some_and(|x| x == "toml") {
                    files.push((0, e.path()));
                }
            }
        }
        files.push((1, root.join("flight/config/default.toml")));
        files.push((1, root.join("deploy/jetson.toml")));
        let m = root.join("policy/weights/td3_apf/manifest.json");
        files.push((2, m.clone()));
        let w = root.join("policy/weights/td3_apf/actor.safetensors");
        files.push((3, w.clone()));
        let manifest = std::fs::read(&m)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let weights = std::fs::read(&w).unwrap_or_default();
        let gm = root.join("team/weights/gat/manifest.json");
        files.push((4, gm.clone()));
        let gw = root.join("team/weights/gat/gat.safetensors");
        files.push((5, gw.clone()));
        let gat_manifest = std::fs::read(&gm)
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let gat_weights = std::fs::read(&gw).unwrap_or_default();
        let mut learners = Vec::new();
        for algo in ["d3qn", "fuzzy", "sac"] {
            let dir = root.join("policy/weights/learners").join(algo);
            let (m, w) = (dir.join("manifest.json"), dir.join("actor.safetensors"));
            let manifest = std::fs::read(&m)
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok());
            if let (Some(manifest), Ok(bytes)) = (manifest, std::fs::read(&w)) {
                learners.push((manifest, bytes));
                files.push((6, m));
                files.push((7, w));
            }
        }
        let layout = world::World::from_file(&root.join("team/layouts/demonstration.toml"))
            .ok()
            .and_then(|w| {
                team_link::graph::WaypointGraph::from_world(&w, &Default::default(), 1.5).ok()
            });
        Self {
            files,
            manifest,
            weights,
            learners,
            gat_manifest,
            gat_weights,
            layout,
        }
    }
}

impl Loaders {
    /// One allocation run on the demonstration layout with a loaded allocator network.
    fn fly_gat(&self, loaded: Result<policy::gat::LoadedGat, policy::net::LoadError>) {
        let (Ok(l), Some(g)) = (loaded, &self.layout) else {
            return;
        };
        if let Ok(mut gat) = team::gat::Gat::new(l) {
            let m = team::alloc::run(g, &g.starts(), &g.tasks(), &mut gat);
            std::hint::black_box(m.makespan_m);
        }
    }
}

impl Default for Loaders {
    fn default() -> Self {
        Self::new()
    }
}

impl Target for Loaders {
    fn name(&self) -> &'static str {
        "loaders"
    }
    fn corpus(&mut self, _rng: &mut Rng) -> Vec<Vec<u8>> {
        // The learners' files come in order, a manifest and its weights for each: the second
        // byte of their inputs names the learner whose other half they are loaded with.
        let mut learner = 0u8;
        self.files
            .iter()
            .filter_map(|(tag, p)| {
                let mut v = vec![*tag];
                if *tag >= 6 {
                    v.push(learner);
                    if *tag == 7 {
                        learner += 1;
                    }
                }
                v.extend(std::fs::read(p).ok()?);
                Some(v)
            })
            .collect()
    }
    fn run(&mut self, input: &[u8]) {
        let Some((&tag, rest)) = input.split_first() else {
            return;
        };
        let text = String::from_utf8_lossy(rest);
        match tag % 6 {
            0 => {
                if let Ok(w) = world::World::from_toml(&text) {
                    // What the flight log and the team layer do with a map.
                    std::hint::black_box(w.to_toml());
                    let _ =
                        team_link::graph::WaypointGraph::from_world(&w, &Default::default(), 1.5);
                }
            }
            1 => {
                let _ = flight::config::Config::from_toml(&text);
            }
            2 => {
                if let Ok(m) = serde_json::from_slice::<policy::net::manifest::Manifest>(rest) {
                    if let Ok(p) = policy::net::from_parts(m, &self.weights, Path::new("fuzz")) {
                        let _ = policy::net::PolicyGuidance::new(p);
                    }
                }
            }
            4 => {
                if let Ok(m) = serde_json::from_slice::<policy::gat::GatManifest>(rest) {
                    self.fly_gat(policy::gat::from_parts(
                        m,
                        &self.gat_weights,
                        Path::new("fuzz"),
                    ));
                }
            }
            5 => {
                if let Some(m) = self.gat_manifest.clone() {
                    self.fly_gat(policy::gat::from_parts(m, rest, Path::new("fuzz")));
                }
            }
            t @ (6 | 7) => {
                let Some((&which, body)) = rest.split_first() else {
                    return;
                };
                if self.learners.is_empty() {
                    return;
                }
                let (m, w) = &self.learners[which as usize % self.learners.len()];
                let loaded = if t == 6 {
                    match serde_json::from_slice::<policy::net::manifest::Manifest>(body) {
                        Ok(m) => policy::net::from_parts(m, w, Path::new("fuzz")),
                        Err(_) => return,
                    }
                } else {
                    policy::net::from_parts(m.clone(), body, Path::new("fuzz"))
                };
                if let Ok(p) = loaded {
                    if let Ok(mut g) = policy::net::PolicyGuidance::new(p) {
                        use policy::Guidance;
                        std::hint::black_box(g.decide(&policy::obs::Observation::default()));
                    }
                }
            }
            _ => {
                if let Some(m) = &self.manifest {
                    if let Ok(p) = policy::net::from_parts(m.clone(), rest, Path::new("fuzz")) {
                        if let Ok(mut g) = policy::net::PolicyGuidance::new(p) {
                            use policy::Guidance;
                            std::hint::black_box(g.decide(&policy::obs::Observation::default()));
                        }
                    }
                }
            }
        }
    }
}
