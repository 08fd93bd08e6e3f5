//! iceoryx2 transport for sensor samples: publishers for drivers (and the SITL), subscribers
//! that validate samples and tell fresh, stale and dead streams apart.
//!
//! Service names are `sar/v{system_id}/{stream}` with the streams of [`Stream`]; see
//! `perception/LAYOUT.md` for the byte layout other languages must publish.
//!
//! Each stream also has an iceoryx2 event service of the same name. A publisher signals it
//! after every sample ([`SensorPublisher::publish`] does), so a consumer can sleep until a
//! sample is there ([`WakeListener`]) instead of polling. Publishers that do not signal still
//! work: the consumer's wait times out and it polls.

use crate::samples::{
    DepthImage, ImuSample, LidarScan, SampleHeader, SlamPose, Validate, VehicleStatus,
};
use crate::stream::{Stamped, StreamState};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory;
use iceoryx2::service::port_factory::PortFactory as _;
use std::fmt::Debug;
use std::time::Duration;

/// Errors of the transport.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TransportError {
    /// The iceoryx2 node could not be created.
    #[error("iceoryx2 node: {0}")]
    Node(String),
    /// The service could not be opened or created (e.g. a layout mismatch).
    #[error("iceoryx2 service {name}: {reason}")]
    Service {
        /// Service name.
        name: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// A port could not be created.
    #[error("iceoryx2 port on {name}: {reason}")]
    Port {
        /// Service name.
        name: String,
        /// What iceoryx2 said.
        reason: String,
    },
    /// Sending failed.
    #[error("iceoryx2 send: {0}")]
    Send(String),
    /// Waiting for a wake-up event failed.
    #[error("iceoryx2 wait: {0}")]
    Wait(String),
}

/// The error for a port of service `name` that could not be made.
fn port_error<E: Debug>(name: &str) -> impl FnOnce(E) -> TransportError + '_ {
    move |e| TransportError::Port {
        name: name.to_string(),
        reason: format!("{e:?}"),
    }
}

/// Payload types that can travel as sensor samples.
pub trait SensorPayload: Debug + Copy + ZeroCopySend + Validate + Stamped + 'static {
    /// Mutable header (publishers stamp the sequence number).
    fn header_mut(&mut self) -> &mut SampleHeader;
}

macro_rules! payload {
    ($t:ty) => {
        impl SensorPayload for $t {
            fn header_mut(&mut self) -> &mut SampleHeader {
                &mut self.header
            }
        }
    };
}
payload!(ImuSample);
payload!(LidarScan);
payload!(DepthImage);
payload!(SlamPose);
payload!(VehicleStatus);

/// Removes shared-memory resources left behind by crashed processes; returns how many dead
/// nodes were cleaned up.
pub fn cleanup_dead_nodes() -> usize {
    let mut cleaned = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(dead) = state {
            if dead.try_remove_stale_resources().is_ok() {
                cleaned += 1;
            }
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Samples an IMU subscriber holds (iceoryx2's default is 2): the flight loop sleeps through
/// the samples between two decisions and takes them in order at the next wake-up, instead of
/// waking for each (`perception/LAYOUT.md`). The other streams are read as their newest.
pub const IMU_BUFFER: usize = 8;

/// An iceoryx2 node for one process, with signal handling left to the application.
pub struct SensorNode {
    node: Node<ipc::Service>,
    system_id: u8,
}

impl Debug for SensorNode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SensorNode")
            .field("system_id", &self.system_id)
            .finish()
    }
}

impl SensorNode {
    /// Creates the node (after cleaning up dead nodes) for vehicle `system_id`.
    ///
    /// # Errors
    /// [`TransportError::Node`].
    pub fn new(name: &str, system_id: u8) -> Result<Self, TransportError> {
        // iceoryx2 warns on stderr that it runs without a config file, which is what we want;
        // keep its errors, drop the noise (IOX2_LOG_LEVEL still overrides).
        set_log_level_from_env_or(LogLevel::Error);
        cleanup_dead_nodes();
        let node_name = NodeName::new(name).map_err(|e| TransportError::Node(format!("{e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| TransportError::Node(format!("{e:?}")))?;
        Ok(Self { node, system_id })
    }

    /// The vehicle whose services this node opens.
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    /// The iceoryx2 name of `stream`, shared by its samples' and its event's services.
    fn name_of(&self, stream: Stream) -> Result<(String, ServiceName), TransportError> {
        let name = stream.service_name(self.system_id);
        let service_name = name
            .as_str()
            .try_into()
            .map_err(|e| TransportError::Service {
                name: name.clone(),
                reason: format!("{e:?}"),
            })?;
        Ok((name, service_name))
    }

    fn service<T: SensorPayload>(
        &self,
        stream: Stream,
    ) -> Result<(String, PortFactory<ipc::Service, T, ()>), TransportError> {
        let (name, service_name) = self.name_of(stream)?;
        let builder = || {
            self.node
                .service_builder(&service_name)
                .publish_subscribe::<T>()
        };
        // The IMU's subscribers may hold a decision's worth of samples (`IMU_BUFFER`). A
        // service that a driver made with iceoryx2's default (2) is opened as it is; its
        // subscribers then hold 2, and the flight loop wakes for every sample.
        let made = match stream {
            Stream::Imu => builder()
                .subscriber_max_buffer_size(IMU_BUFFER)
                .open_or_create()
                .or_else(|_| builder().open_or_create()),
            _ => builder().open_or_create(),
        };
        let service = made.map_err(|e| TransportError::Service {
            name: name.clone(),
            reason: format!("{e:?}"),
        })?;
        Ok((name, service))
    }

    /// The wake-up event service of `stream` (same name as its samples' service).
    fn event(
        &self,
        stream: Stream,
    ) -> Result<(String, EventFactory<ipc::Service>), TransportError> {
        let (name, service_name) = self.name_of(stream)?;
        let service = self
            .node
            .service_builder(&service_name)
            .event()
            .open_or_create()
            .map_err(|e| TransportError::Service {
                name: format!("{name} (event)"),
                reason: format!("{e:?}"),
            })?;
        Ok((name, service))
    }

    /// A publisher for `stream` that signals the stream's event after each sample.
    ///
    /// # Errors
    /// [`TransportError`] when the service or port cannot be made.
    pub fn publisher<T: SensorPayload>(
        &self,
        stream: Stream,
    ) -> Result<SensorPublisher<T>, TransportError> {
        let (name, service) = self.service::<T>(stream)?;
        let publisher = service
            .publisher_builder()
            .create()
            .map_err(port_error(&name))?;
        let (_, event) = self.event(stream)?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(port_error(&format!("{name} (event)")))?;
        Ok(SensorPublisher {
            publisher,
            _service: service,
            notifier,
            _event: event,
            seq: 0,
        })
    }

    /// A listener on `stream`'s wake-up event.
    ///
    /// # Errors
    /// [`TransportError`] when the event service or port cannot be made.
    pub fn wake_listener(&self, stream: Stream) -> Result<WakeListener, TransportError> {
        let (name, event) = self.event(stream)?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(port_error(&format!("{name} (event)")))?;
        Ok(WakeListener {
            listener,
            _event: event,
        })
    }

    /// A subscriber for `stream`.
    ///
    /// # Errors
    /// [`TransportError`] when the service or port cannot be made.
    pub fn subscriber<T: SensorPayload>(
        &self,
        stream: Stream,
    ) -> Result<SensorSubscriber<T>, TransportError> {
        let (name, service) = self.service::<T>(stream)?;
        let builder = service.subscriber_builder();
        let builder = match stream {
            Stream::Imu => builder
                .buffer_size(IMU_BUFFER.min(service.static_config().subscriber_max_buffer_size())),
            _ => builder,
        };
        let subscriber = builder.create().map_err(port_error(&name))?;
        Ok(SensorSubscriber {
            subscriber,
            service,
            state: StreamState::new(stream),
            last_seq: None,
            stats: StreamStats::default(),
        })
    }
}

/// Publishes samples of one stream, numbering them, and signals the stream's event.
pub struct SensorPublisher<T: SensorPayload> {
    publisher: Publisher<ipc::Service, T, ()>,
    _service: PortFactory<ipc::Service, T, ()>,
    notifier: Notifier<ipc::Service>,
    _event: EventFactory<ipc::Service>,
    seq: u64,
}

impl<T: SensorPayload> SensorPublisher<T> {
    /// Sends a copy of `sample`, with the next sequence number written into its header.
    ///
    /// # Errors
    /// [`TransportError::Send`] when no sample could be loaned or delivered.
    pub fn publish(&mut self, sample: &T) -> Result<(), TransportError> {
        let mut s = *sample;
        s.header_mut().seq = self.seq;
        self.seq += 1;
        let loan = self
            .publisher
            .loan_uninit()
            .map_err(|e| TransportError::Send(format!("{e:?}")))?;
        loan.write_payload(s)
            .send()
            .map_err(|e| TransportError::Send(format!("{e:?}")))?;
        // After the sample is in the queue, so a woken listener finds it. A lost signal costs
        // a listener one timeout, not the sample, so it does not fail the publish.
        let _ = self.notifier.notify();
        Ok(())
    }
}

impl<T: SensorPayload> SensorPublisher<T> {
    /// Sends a copy of `sample` with its header as it is (a relay's: the sequence number and
    /// stamp that the driver gave it), and signals the stream's event.
    ///
    /// # Errors
    /// [`TransportError::Send`] when no sample could be loaned or delivered.
    pub fn forward(&mut self, sample: &T) -> Result<(), TransportError> {
        let loan = self
            .publisher
            .loan_uninit()
            .map_err(|e| TransportError::Send(format!("{e:?}")))?;
        loan.write_payload(*sample)
            .send()
            .map_err(|e| TransportError::Send(format!("{e:?}")))?;
        let _ = self.notifier.notify();
        Ok(())
    }
}

/// Sleeps until a stream's publisher signals a sample, or a timeout passes.
pub struct WakeListener {
    listener: Listener<ipc::Service>,
    _event: EventFactory<ipc::Service>,
}

impl Debug for WakeListener {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WakeListener").finish_non_exhaustive()
    }
}

impl WakeListener {
    /// Blocks until at least one signal arrives or `timeout` passes; returns how many signals
    /// were pending (0: timed out). Takes every pending signal, so a listener that fell behind
    /// wakes once, not once per sample.
    ///
    /// # Errors
    /// [`TransportError::Wait`] when the underlying wait fails (not on timeout or EINTR).
    pub fn wait(&self, timeout: Duration) -> Result<u64, TransportError> {
        // iceoryx2 hands the timeout to SO_RCVTIMEO as whole microseconds, and a zero there
        // means "never time out": a sub-microsecond timeout would sleep until the next signal,
        // forever when the publisher is dead. So round up, and never ask for zero.
        if timeout.is_zero() {
            return self.take();
        }
        let timeout =
            Duration::from_micros(timeout.as_nanos().div_ceil(1000).min(u64::MAX as u128) as u64);
        self.listener
            .timed_wait(|_| {}, timeout)
            .map_err(|e| TransportError::Wait(format!("{e:?}")))
    }

    /// Takes the pending signals without blocking; returns how many there were.
    ///
    /// # Errors
    /// [`TransportError::Wait`] when the underlying call fails.
    pub fn take(&self) -> Result<u64, TransportError> {
        self.listener
            .try_wait(|_| {})
            .map_err(|e| TransportError::Wait(format!("{e:?}")))
    }
}

pub use crate::stream::{Freshness, Stream, StreamStats};

/// Receives one stream, validates samples and keeps the newest valid one.
pub struct SensorSubscriber<T: SensorPayload> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    service: PortFactory<ipc::Service, T, ()>,
    state: StreamState<T>,
    last_seq: Option<u64>,
    stats: StreamStats,
}

impl<T: SensorPayload> SensorSubscriber<T> {
    /// Drains the queue; returns the newest valid sample that arrived, if any. `now_ns` is the
    /// arrival time on CLOCK_MONOTONIC. Invalid samples are counted and dropped.
    pub fn poll(&mut self, now_ns: u64) -> Option<T> {
        let newest = self.receive()?;
        self.state.accept(&newest, now_ns);
        Some(newest)
    }

    /// Drains the queue like [`Self::poll`] and counts, but keeps no state: for a consumer
    /// that keeps its own [`StreamState`] (the flight loop, so that its replay is the same).
    pub fn receive(&mut self) -> Option<T> {
        let mut newest = None;
        self.receive_each(|s| newest = Some(*s));
        newest
    }

    /// The oldest valid sample in the queue, if any, counted as [`Self::receive`] counts (the
    /// flight loop takes the IMU so, one sample per estimator step, none dropped).
    pub fn take_oldest(&mut self) -> Option<T> {
        while let Ok(Some(sample)) = self.subscriber.receive() {
            let s: T = *sample;
            if self.count(&s) {
                return Some(s);
            }
        }
        None
    }

    /// How many samples this subscriber's queue holds before the oldest is overwritten.
    pub fn buffer_size(&self) -> usize {
        self.subscriber.buffer_size()
    }

    /// Counts a received sample; false for an invalid one (dropped).
    fn count(&mut self, s: &T) -> bool {
        if s.validate().is_err() {
            self.stats.rejected += 1;
            return false;
        }
        let seq = s.header().seq;
        if self.last_seq.is_some_and(|prev| seq > prev + 1) {
            self.stats.gaps += 1;
        }
        self.last_seq = Some(seq);
        self.stats.received += 1;
        true
    }

    /// Drains the queue in order, handing `each` every valid sample (a relay's: it keeps
    /// none back); counts as [`Self::receive`] does. Returns how many it handed on.
    pub fn receive_each(&mut self, mut each: impl FnMut(&T)) -> usize {
        let mut n = 0;
        while let Ok(Some(sample)) = self.subscriber.receive() {
            let s: T = *sample;
            if self.count(&s) {
                n += 1;
                each(&s);
            }
        }
        n
    }

    /// The newest valid sample [`Self::poll`] took.
    pub fn latest(&self) -> Option<&T> {
        self.state.latest()
    }

    /// Whether any publisher is connected to the stream.
    pub fn publisher_connected(&self) -> bool {
        self.service.dynamic_config().number_of_publishers() > 0
    }

    /// Freshness at `now_ns` (CLOCK_MONOTONIC) of what [`Self::poll`] took.
    pub fn freshness(&self, now_ns: u64) -> Freshness {
        self.state.freshness(now_ns, self.publisher_connected())
    }

    /// Counters so far.
    pub fn stats(&self) -> StreamStats {
        self.stats
    }
}
