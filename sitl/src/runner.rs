//! Real-time runner: the lockstep simulation paced by the wall clock, its endpoint on UDP.
//!
//! One tokio task owns the simulation and both sockets, so nothing is shared or locked.

use crate::commander::{FlightMode, LandedState};
use crate::endpoint::{Endpoint, LinkKind, LinkStats};
use crate::faults::Gate;
use crate::sensors::{Camera, SensorConfig, SensorSink, SensorSuite};
use crate::sim::{CrashRecord, Sim, SimConfig, SimError};
use nalgebra::Vector3;
use perception::samples::{DepthImage, ImuSample, LidarScan, SlamPose};
use perception::transport::{SensorNode, SensorPublisher, Stream, TransportError};
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::net::UdpSocket;
use tokio::sync::{oneshot, watch};
use world::World;

/// PX4 SITL's UDP ports for one instance (REFERENCE.md section 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Ports {
    /// Where the offboard/API link listens (14580 + i).
    pub onboard_listen: u16,
    /// Where the offboard/API link sends until it hears a peer (14540 + i).
    pub onboard_remote: u16,
    /// Where the ground-control link listens (18570 + i).
    pub gcs_listen: u16,
    /// Where the ground-control link sends until it hears a peer (14550 + i).
    pub gcs_remote: u16,
    /// Where PX4 SIH's display link listens (19450 + i).
    pub display_listen: u16,
    /// Where the display link sends the ground truth (19410 + i).
    pub display_remote: u16,
}

impl Ports {
    /// Ports of PX4 SITL instance `instance` (each port shifted by the instance number).
    pub fn for_instance(instance: u8) -> Self {
        let i = u16::from(instance);
        Self {
            onboard_listen: 14580 + i,
            onboard_remote: 14540 + i,
            gcs_listen: 18570 + i,
            gcs_remote: 14550 + i,
            display_listen: 19450 + i,
            display_remote: 19410 + i,
        }
    }
}

/// How to run a stand-in vehicle.
#[derive(Debug, Clone)]
pub struct SitlOptions {
    /// PX4 SITL instance number: shifts the ports by `instance`, system id `instance + 1`.
    pub instance: u8,
    /// Simulation configuration.
    pub sim: SimConfig,
    /// Address to bind and to send to; loopback unless a test sets up its own hosts.
    pub host: IpAddr,
    /// Where the links send until a peer is heard, if not `host`: the companion computer's
    /// address on a two-host bench (PX4's `mavlink start -t PARTNER`).
    pub partner: Option<IpAddr>,
    /// Simulated seconds per wall-clock second (1.0 = real time).
    pub speed: f64,
    /// Simulated sensors published over iceoryx2 (`None`: MAVLink only).
    pub sensors: Option<SensorConfig>,
    /// Publish the sensors as this vehicle's services (`sar/vN/...`) instead of its own
    /// system id's: a driver between the SITL and the flight process (the ROS 2 bridge's
    /// bench) republishes them under the vehicle's.
    pub sensor_id: Option<u8>,
    /// Fault injection: sensor publishers killed (and restarted), streams stalled.
    pub sensor_faults: crate::faults::SensorFaults,
    /// Several vehicles in one world: the shared positions and this vehicle's slot.
    pub team: Option<(Arc<TeamPositions>, usize)>,
    /// Require MAVLink 2 signing with this key on every link, as an autopilot that enforces
    /// signing does (`Endpoint::set_signing_key`); None accepts everything, as PX4 v1.16.
    pub signing_key: Option<mavlink_bridge::signing::SigningKey>,
}

/// Where the vehicles of one world are, shared by their simulation threads so each sees the
/// others (as boxes, [`World::set_movers`]). Lock-free: one writer per slot.
#[derive(Debug)]
pub struct TeamPositions {
    slots: Vec<[AtomicU64; 3]>,
}

impl TeamPositions {
    /// Slots for `n` vehicles, none placed yet.
    pub fn new(n: usize) -> Arc<Self> {
        let nan = f64::NAN.to_bits();
        Arc::new(Self {
            slots: (0..n)
                .map(|_| {
                    [
                        AtomicU64::new(nan),
                        AtomicU64::new(nan),
                        AtomicU64::new(nan),
                    ]
                })
                .collect(),
        })
    }

    pub(crate) fn store(&self, i: usize, p: &Vector3<f64>) {
        if let Some(s) = self.slots.get(i) {
            for k in 0..3 {
                s[k].store(p[k].to_bits(), Ordering::Relaxed);
            }
        }
    }

    /// Positions of every placed vehicle but `me`, into `out`.
    pub(crate) fn others(&self, me: usize, out: &mut Vec<Vector3<f64>>) {
        out.clear();
        for (i, s) in self.slots.iter().enumerate() {
            let p = Vector3::new(
                f64::from_bits(s[0].load(Ordering::Relaxed)),
                f64::from_bits(s[1].load(Ordering::Relaxed)),
                f64::from_bits(s[2].load(Ordering::Relaxed)),
            );
            if i != me && p.iter().all(|v| v.is_finite()) {
                out.push(p);
            }
        }
    }
}

impl Default for SitlOptions {
    fn default() -> Self {
        Self {
            instance: 0,
            // As the binary: the autopilot's estimate is off the truth as PX4 SIH's is.
            sim: SimConfig::px4_sih_estimate(1),
            host: IpAddr::V4(Ipv4Addr::LOCALHOST),
            partner: None,
            sensor_id: None,
            speed: 1.0,
            sensors: None,
            sensor_faults: Default::default(),
            team: None,
            signing_key: None,
        }
    }
}

/// Why the stand-in could not start or stopped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SitlError {
    /// The simulation could not be built.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A socket could not be bound.
    #[error("cannot bind UDP {addr}: {source}")]
    Bind {
        /// Address asked for.
        addr: SocketAddr,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The speed factor is not a positive finite number.
    #[error("speed factor {0} must be a positive number")]
    BadSpeed(f64),
    /// Receiving from a socket failed.
    #[error("UDP receive failed: {0}")]
    Recv(std::io::Error),
    /// The sensor transport could not be set up.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// The simulation thread could not start.
    #[error("cannot start the simulation thread: {0}")]
    Thread(std::io::Error),
}

/// Ground truth and link counters, published for tests and tools.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// Simulation time, seconds.
    pub time_s: f64,
    /// True position, local NED, metres.
    pub pos_ned_m: Vector3<f64>,
    /// True velocity, local NED, m/s.
    pub vel_ned_m_s: Vector3<f64>,
    /// True heading, radians.
    pub yaw_rad: f64,
    /// Armed.
    pub armed: bool,
    /// Flight mode.
    pub mode: FlightMode,
    /// Landed state.
    pub landed: LandedState,
    /// Crashes so far.
    pub crashes: Vec<CrashRecord>,
    /// Counters of the onboard link.
    pub onboard_link: LinkStats,
    /// Counters of the ground-control link.
    pub gcs_link: LinkStats,
    /// Height of the surface under the vehicle, metres up (the floor or a platform).
    pub ground_up_m: f64,
    /// The stamp a sensor sample taken now carries (CLOCK_MONOTONIC ns); None without sensors.
    pub sensor_stamp_ns: Option<u64>,
    /// The SLAM pose's z error, metres (NED); None without sensors.
    pub slam_z_error_m: Option<f64>,
    /// Closest approach to a team-mate so far (centre to centre), metres; None alone.
    pub min_teammate_distance_m: Option<f64>,
    /// The last vision pose received (ODOMETRY), in the sender's frame; None before any.
    pub vision_pos_m: Option<[f32; 3]>,
}

fn truth_of(sim: &Sim, endpoint: &Endpoint, sensors: Option<&SensorSuite>) -> Truth {
    let v = &sim.vehicle.state;
    Truth {
        ground_up_m: sim.world.surface_below_m(
            v.pos_ned_m.x,
            v.pos_ned_m.y,
            -v.pos_ned_m.z + crate::vehicle::STEP_UP_M,
        ),
        sensor_stamp_ns: sensors.map(|s| s.stamp_ns(sim.now_s())),
        slam_z_error_m: sensors.map(SensorSuite::slam_z_error_m),
        min_teammate_distance_m: None,
        vision_pos_m: endpoint.last_odometry(),
        time_s: sim.now_s(),
        pos_ned_m: v.pos_ned_m,
        vel_ned_m_s: v.vel_ned_m_s,
        yaw_rad: v.yaw_rad,
        armed: sim.commander.armed(),
        mode: sim.commander.mode(),
        landed: sim.commander.landed_state(v),
        crashes: sim.crashes().to_vec(),
        onboard_link: endpoint.stats(0),
        gcs_link: endpoint.stats(1),
    }
}

/// A running stand-in vehicle.
#[derive(Debug)]
pub struct SitlHandle {
    truth: watch::Receiver<Truth>,
    stop: Option<oneshot::Sender<()>>,
    thread: Option<std::thread::JoinHandle<Result<(), SitlError>>>,
    /// The ports in use.
    pub ports: Ports,
    /// MAVLink system id of the vehicle.
    pub system_id: u8,
    /// Where its links send until a peer is heard.
    pub partner: IpAddr,
}

impl SitlHandle {
    /// The latest ground truth.
    pub fn truth(&self) -> Truth {
        self.truth.borrow().clone()
    }

    /// A receiver that sees every truth update.
    pub fn watch(&self) -> watch::Receiver<Truth> {
        self.truth.clone()
    }

    /// Stops the simulation and waits for its task.
    ///
    /// # Errors
    /// The error that stopped the task, if it failed on its own.
    pub async fn stop(mut self) -> Result<(), SitlError> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let Some(thread) = self.thread.take() else {
            return Ok(());
        };
        match tokio::task::spawn_blocking(move || thread.join()).await {
            Ok(Ok(r)) => r,
            // The loop never panics by design; treat a lost thread as stopped.
            _ => Ok(()),
        }
    }
}

impl Drop for SitlHandle {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// Publishes simulated samples over iceoryx2.
pub(crate) struct IceoryxSink {
    _node: SensorNode,
    imu: SensorPublisher<ImuSample>,
    scan: SensorPublisher<LidarScan>,
    fwd: SensorPublisher<DepthImage>,
    down: SensorPublisher<DepthImage>,
    up: SensorPublisher<DepthImage>,
    pose: SensorPublisher<SlamPose>,
    failures: u64,
}

impl IceoryxSink {
    pub(crate) fn new(system_id: u8) -> Result<Self, TransportError> {
        let node = SensorNode::new(&format!("sitl-v{system_id}"), system_id)?;
        Ok(Self {
            imu: node.publisher(Stream::Imu)?,
            scan: node.publisher(Stream::Scan)?,
            fwd: node.publisher(Stream::DepthForward)?,
            down: node.publisher(Stream::DepthDown)?,
            up: node.publisher(Stream::DepthUp)?,
            pose: node.publisher(Stream::Pose)?,
            _node: node,
            failures: 0,
        })
    }
}

impl SensorSink for IceoryxSink {
    fn imu(&mut self, s: &ImuSample) {
        self.failures += u64::from(self.imu.publish(s).is_err());
    }
    fn scan(&mut self, s: &LidarScan) {
        self.failures += u64::from(self.scan.publish(s).is_err());
    }
    fn depth(&mut self, camera: Camera, s: &DepthImage) {
        let p = match camera {
            Camera::Forward => &mut self.fwd,
            Camera::Down => &mut self.down,
            Camera::Up => &mut self.up,
        };
        self.failures += u64::from(p.publish(s).is_err());
    }
    fn pose(&mut self, s: &SlamPose) {
        self.failures += u64::from(self.pose.publish(s).is_err());
    }
}

fn bind(host: IpAddr, port: u16) -> Result<std::net::UdpSocket, SitlError> {
    let addr = SocketAddr::new(host, port);
    let socket =
        std::net::UdpSocket::bind(addr).map_err(|source| SitlError::Bind { addr, source })?;
    socket
        .set_nonblocking(true)
        .map_err(|source| SitlError::Bind { addr, source })?;
    Ok(socket)
}

/// Binds the PX4 ports and starts the simulation in real time (scaled by `speed`) on its own
/// thread, which owns the simulation, the sockets and the sensor publishers.
///
/// # Errors
/// [`SitlError`] when the simulation is misconfigured, a port is taken or the sensor
/// transport cannot be opened.
pub async fn start(world: World, options: SitlOptions) -> Result<SitlHandle, SitlError> {
    if !(options.speed.is_finite() && options.speed > 0.0) {
        return Err(SitlError::BadSpeed(options.speed));
    }
    let sim = Sim::new(world, options.sim.clone())?;
    let ports = Ports::for_instance(options.instance);
    let system_id = options.instance.saturating_add(1);
    let sensor_id = options.sensor_id.unwrap_or(system_id);
    let onboard = bind(options.host, ports.onboard_listen)?;
    let gcs = bind(options.host, ports.gcs_listen)?;
    let display = bind(options.host, ports.display_listen)?;
    let mut endpoint = Endpoint::new(
        system_id,
        &[LinkKind::Onboard, LinkKind::Gcs, LinkKind::Display],
        sim.commander.mode(),
    );
    endpoint.set_signing_key(options.signing_key.clone());
    let (truth_tx, truth_rx) = watch::channel(truth_of(&sim, &endpoint, None));
    let (stop_tx, stop_rx) = oneshot::channel();
    let (ready_tx, ready_rx) = oneshot::channel();
    let partner = options.partner.unwrap_or(options.host);
    let peers = [
        SocketAddr::new(partner, ports.onboard_remote),
        SocketAddr::new(partner, ports.gcs_remote),
        SocketAddr::new(partner, ports.display_remote),
    ];
    let thread = std::thread::Builder::new()
        .name(format!("sitl-{system_id}"))
        .spawn(move || -> Result<(), SitlError> {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(SitlError::Thread)?;
            rt.block_on(async move {
                // Sensors live on this thread: iceoryx2 ports stay where they were made.
                let sensors = match options.sensors {
                    Some(cfg) => match IceoryxSink::new(sensor_id) {
                        Ok(sink) => Some((
                            SensorSuite::new(cfg, perception::time::monotonic_now_ns()),
                            Some(sink),
                            sensor_id,
                        )),
                        Err(e) => {
                            let _ = ready_tx.send(Err(SitlError::from(e)));
                            return Ok(());
                        }
                    },
                    None => None,
                };
                let sockets = [
                    UdpSocket::from_std(onboard).map_err(SitlError::Recv)?,
                    UdpSocket::from_std(gcs).map_err(SitlError::Recv)?,
                    UdpSocket::from_std(display).map_err(SitlError::Recv)?,
                ];
                let _ = ready_tx.send(Ok(()));
                run_loop(
                    sim,
                    endpoint,
                    (sockets, peers),
                    options.speed,
                    (sensors, options.sensor_faults, options.team),
                    truth_tx,
                    stop_rx,
                )
                .await
            })
        })
        .map_err(SitlError::Thread)?;
    match ready_rx.await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(e),
        Err(_) => {
            return match thread.join() {
                Ok(Err(e)) => Err(e),
                _ => Err(SitlError::Thread(std::io::Error::other(
                    "simulation thread ended early",
                ))),
            }
        }
    }
    Ok(SitlHandle {
        truth: truth_rx,
        stop: Some(stop_tx),
        thread: Some(thread),
        ports,
        system_id,
        partner,
    })
}

/// Sends what the endpoint queued on every link.
fn flush(
    endpoint: &mut Endpoint,
    sockets: &[UdpSocket; LINKS],
    peers: &[SocketAddr; LINKS],
    buf: &mut Vec<u8>,
) {
    for (link, (socket, peer)) in sockets.iter().zip(peers).enumerate() {
        endpoint.take_outgoing(link, buf, |frame| {
            // A missing listener on loopback (ECONNREFUSED) is normal; telemetry is best effort.
            let _ = socket.try_send_to(frame, *peer);
        });
    }
}

/// Onboard, GCS and display links, in the endpoint's link order.
const LINKS: usize = 3;

/// The first datagram to arrive on any link, with the link's index.
async fn recv_any(
    sockets: &[UdpSocket; LINKS],
    bufs: &mut [Vec<u8>; LINKS],
) -> (usize, std::io::Result<(usize, SocketAddr)>) {
    let [b0, b1, b2] = bufs;
    tokio::select! {
        r = sockets[0].recv_from(b0) => (0, r),
        r = sockets[1].recv_from(b1) => (1, r),
        r = sockets[2].recv_from(b2) => (2, r),
    }
}

/// What a run may add to the bare vehicle: sensors (the publishers None while killed), their
/// faults, a team slot.
type Extras = (
    Option<(SensorSuite, Option<IceoryxSink>, u8)>,
    crate::faults::SensorFaults,
    Option<(Arc<TeamPositions>, usize)>,
);

async fn run_loop(
    mut sim: Sim,
    mut endpoint: Endpoint,
    (sockets, mut peers): ([UdpSocket; LINKS], [SocketAddr; LINKS]),
    speed: f64,
    (mut sensors, faults, team): Extras,
    truth_tx: watch::Sender<Truth>,
    mut stop: oneshot::Receiver<()>,
) -> Result<(), SitlError> {
    let dt = sim.dt_s();
    let mut locked = [false; LINKS];
    let mut ticker = tokio::time::interval(Duration::from_secs_f64(dt / speed));
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let started = Instant::now();
    let mut rx = [vec![0u8; 2048], vec![0u8; 2048], vec![0u8; 2048]];
    let mut tx = Vec::with_capacity(300);
    let mut last_truth_s = f64::NEG_INFINITY;
    let mut mates: Vec<Vector3<f64>> = Vec::new();
    let mut closest_mate_m: Option<f64> = None;
    let mut next_restart_s = f64::NEG_INFINITY;
    loop {
        tokio::select! {
            _ = &mut stop => return Ok(()),
            (link, r) = recv_any(&sockets, &mut rx) => {
                let (n, from) = match r {
                    Ok(x) => x,
                    // ICMP port-unreachable from an earlier send surfaces here on Linux.
                    Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                    Err(e) => return Err(SitlError::Recv(e)),
                };
                if !locked[link] { peers[link] = from; locked[link] = true; }
                endpoint.receive(link, &rx[link][..n], &mut sim);
                flush(&mut endpoint, &sockets, &peers, &mut tx);
            }
            _ = ticker.tick() => {
                let target_s = started.elapsed().as_secs_f64() * speed;
                // Catch up after a stall, but never more than 0.25 s in one go.
                let mut budget = (0.25 / dt) as u32;
                while sim.now_s() + dt <= target_s && budget > 0 {
                    sim.step();
                    budget -= 1;
                    if let Some((suite, sink, sensor_id)) = &mut sensors {
                        let now_s = sim.now_s();
                        if !faults.publishers_alive(now_s) {
                            // Dropping the publishers and the node is what a crashed driver
                            // does; the suite runs on, so a restarted one carries on in time.
                            *sink = None;
                        } else if sink.is_none() && now_s >= next_restart_s {
                            match IceoryxSink::new(*sensor_id) {
                                Ok(s) => *sink = Some(s),
                                // Try again in a second, as a supervised driver would.
                                Err(_) => next_restart_s = now_s + 1.0,
                            }
                        }
                        let mut gate = Gate {
                            inner: sink.as_mut(),
                            blocked: faults.stalled(now_s),
                        };
                        suite.poll(&sim.scene(), &mut gate);
                    }
                }
                endpoint.tick(&mut sim);
                flush(&mut endpoint, &sockets, &peers, &mut tx);
                if sim.now_s() - last_truth_s >= 0.02 {
                    last_truth_s = sim.now_s();
                    if let Some((positions, me)) = &team {
                        // Team-mates move at 50 Hz in each other's worlds: enough for sensors
                        // and contact at the speeds flown here.
                        let own = sim.vehicle.state.pos_ned_m;
                        positions.store(*me, &own);
                        positions.others(*me, &mut mates);
                        sim.world.set_movers(&mates);
                        for m in &mates {
                            // Centre to centre: the body origin is at the feet for both.
                            let d = (m - own).norm();
                            closest_mate_m = Some(closest_mate_m.map_or(d, |c: f64| c.min(d)));
                        }
                    }
                    let suite = sensors.as_ref().map(|(suite, _, _)| suite);
                    let mut truth = truth_of(&sim, &endpoint, suite);
                    truth.min_teammate_distance_m = closest_mate_m;
                    let _ = truth_tx.send(truth);
                }
            }
        }
    }
}
