//! Links by URL: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `serial:/dev/ttyX:BAUD`.
//!
//! A link is two tasks: a reader that decodes frames and broadcasts them, and a writer that
//! owns the encoder, so the sequence number counts per link without a lock.

use crate::codec::{decode_datagram_raw, DecodeStats, Encoder, Frame, StreamDecoder};
use crate::signing::{Signer, SigningKey, Verifier};
use mavlink::dialects::common::MavMessage;
use std::net::SocketAddr;
use std::net::UdpSocket;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use tokio::io::unix::AsyncFd;
use tokio::io::Interest;
use tokio::sync::{broadcast, mpsc};

/// A parsed connection URL.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkUrl {
    /// Listen on this address; send to whoever spoke first.
    UdpIn(SocketAddr),
    /// Send to this address from an ephemeral port.
    UdpOut(SocketAddr),
    /// A serial device at a baud rate.
    Serial {
        /// Device path.
        path: String,
        /// Baud rate.
        baud: u32,
    },
}

/// Why a URL or a link could not be opened.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LinkError {
    /// The URL does not have a supported form.
    #[error("bad link URL `{url}`: {reason} (expected udpin:HOST:PORT, udpout:HOST:PORT or serial:/dev/PATH:BAUD)")]
    BadUrl {
        /// The URL given.
        url: String,
        /// What is wrong with it.
        reason: &'static str,
    },
    /// The socket or device could not be opened.
    #[error("cannot open {what}: {source}")]
    Open {
        /// What was being opened.
        what: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The link's tasks have stopped.
    #[error("link closed")]
    Closed,
}

impl LinkUrl {
    /// Parses a URL (`udpin:`/`udpout:` accept an optional `//` after the colon, as MAVSDK's do).
    ///
    /// # Errors
    /// [`LinkError::BadUrl`] naming what is wrong.
    pub fn parse(url: &str) -> Result<Self, LinkError> {
        let bad = |reason| LinkError::BadUrl {
            url: url.to_string(),
            reason,
        };
        let (scheme, rest) = url.split_once(':').ok_or_else(|| bad("missing scheme"))?;
        let rest = rest.strip_prefix("//").unwrap_or(rest);
        match scheme {
            "udpin" | "udpout" => {
                let addr: SocketAddr = rest
                    .parse()
                    .map_err(|_| bad("HOST:PORT is not an IP address and port"))?;
                Ok(if scheme == "udpin" {
                    LinkUrl::UdpIn(addr)
                } else {
                    LinkUrl::UdpOut(addr)
                })
            }
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(|| bad("missing :BAUD"))?;
                let baud: u32 = baud.parse().map_err(|_| bad("BAUD is not a number"))?;
                if path.is_empty() {
                    return Err(bad("empty device path"));
                }
                if crate::serial::speed_constant(baud).is_none() {
                    return Err(bad("unsupported baud rate"));
                }
                Ok(LinkUrl::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            _ => Err(bad("unknown scheme")),
        }
    }
}

/// Counters shared by a link's tasks.
#[derive(Debug, Default)]
pub struct LinkCounters {
    /// Frames decoded.
    pub frames_in: AtomicU64,
    /// Frames rejected by the decoder (bad CRC, truncated, unknown, malformed).
    pub rejected_in: AtomicU64,
    /// Frames sent.
    pub frames_out: AtomicU64,
    /// Frames dropped because no peer was known yet (udpin before the first packet).
    pub dropped_no_peer: AtomicU64,
    /// Frames refused on a signed link (unsigned, wrongly signed or replayed).
    pub refused_in: AtomicU64,
}

/// The running link: send messages in, receive decoded frames out.
#[derive(Debug, Clone)]
pub struct Link {
    tx: mpsc::Sender<MavMessage>,
    frames: broadcast::Sender<Frame>,
    direct: Option<Arc<DirectSender>>,
    /// Counters of the link's traffic.
    pub counters: Arc<LinkCounters>,
}

/// Sends frames of a UDP link from the caller's thread, without waking the link's tasks.
///
/// The control loop's setpoint takes this path: handing it to the writer task means waking the
/// runtime thread, which costs more than everything else between sample and datagram (see
/// docs/benchmarks.md). A non-blocking `sendto` on loopback never waits. It shares the link's
/// socket, peer and sequence numbers.
#[derive(Debug)]
pub struct DirectSender {
    socket: std::net::UdpSocket,
    peer: Arc<OnceLock<SocketAddr>>,
    encoder: Encoder,
    counters: Arc<LinkCounters>,
}

impl DirectSender {
    /// Encodes `msg` on the stack and sends it now; false if no peer is known yet or the
    /// socket refused (a full send buffer: the streamer's next tick sends again).
    pub fn send(&self, msg: &MavMessage) -> bool {
        let Some(peer) = self.peer.get() else {
            self.counters
                .dropped_no_peer
                .fetch_add(1, Ordering::Relaxed);
            return false;
        };
        let mut buf = [0u8; crate::codec::MAX_FRAME_LEN];
        let Some(n) = self.encoder.encode_into(msg, &mut buf) else {
            return false;
        };
        let sent = self.socket.send_to(&buf[..n], peer).is_ok();
        if sent {
            self.counters.frames_out.fetch_add(1, Ordering::Relaxed);
        }
        sent
    }
}

impl Link {
    /// Queues a message for sending.
    ///
    /// # Errors
    /// [`LinkError::Closed`] once the writer has stopped.
    pub async fn send(&self, msg: MavMessage) -> Result<(), LinkError> {
        self.tx.send(msg).await.map_err(|_| LinkError::Closed)
    }

    /// The link's sender for the caller's own thread (UDP links; None for serial links, whose
    /// writes may block).
    pub fn direct(&self) -> Option<Arc<DirectSender>> {
        self.direct.clone()
    }

    /// A receiver of every frame decoded from now on.
    pub fn subscribe(&self) -> broadcast::Receiver<Frame> {
        self.frames.subscribe()
    }

    /// Opens a link from a URL, sending as `system_id`/`component_id`.
    ///
    /// # Errors
    /// [`LinkError`] when the URL is bad or the socket/device cannot be opened.
    pub async fn open(url: &str, system_id: u8, component_id: u8) -> Result<Self, LinkError> {
        Self::open_signed(url, system_id, component_id, None).await
    }

    /// As [`Link::open`]; with a key, every frame sent is signed (MAVLink 2 signing, link id
    /// 0) and every frame received must be signed with it and not replayed (refusals in
    /// [`LinkCounters::refused_in`]).
    ///
    /// # Errors
    /// As [`Link::open`].
    pub async fn open_signed(
        url: &str,
        system_id: u8,
        component_id: u8,
        key: Option<SigningKey>,
    ) -> Result<Self, LinkError> {
        let url = LinkUrl::parse(url)?;
        let (tx, rx) = mpsc::channel(256);
        let (frames, _) = broadcast::channel(1024);
        let counters = Arc::new(LinkCounters::default());
        let mut encoder = Encoder::new(system_id, component_id);
        // Link id 0 for the writer task, 1 for direct sends: two signing streams.
        let mut direct_signer = None;
        let verifier = key.map(|k| {
            encoder =
                Encoder::new(system_id, component_id).signed(Arc::new(Signer::new(k.clone(), 0)));
            direct_signer = Some(Arc::new(Signer::new(k.clone(), 1)));
            Verifier::new(k, false)
        });
        let direct = match url {
            LinkUrl::UdpIn(addr) => {
                let (socket, direct) =
                    udp_pair(addr, None, &encoder, direct_signer.clone(), &counters)?;
                spawn_udp(
                    socket,
                    direct.peer.clone(),
                    encoder,
                    verifier,
                    rx,
                    frames.clone(),
                    counters.clone(),
                );
                Some(direct)
            }
            LinkUrl::UdpOut(addr) => {
                let local: SocketAddr = if addr.is_ipv4() {
                    "0.0.0.0:0"
                } else {
                    "[::]:0"
                }
                .parse()
                .map_err(|_| LinkError::Closed)?;
                let bind_to = if addr.ip().is_loopback() {
                    SocketAddr::new(addr.ip(), 0)
                } else {
                    local
                };
                let (socket, direct) = udp_pair(
                    bind_to,
                    Some(addr),
                    &encoder,
                    direct_signer.clone(),
                    &counters,
                )?;
                spawn_udp(
                    socket,
                    direct.peer.clone(),
                    encoder,
                    verifier,
                    rx,
                    frames.clone(),
                    counters.clone(),
                );
                Some(direct)
            }
            LinkUrl::Serial { path, baud } => {
                let port = crate::serial::open(&path, baud).map_err(|source| LinkError::Open {
                    what: path.clone(),
                    source,
                })?;
                spawn_serial(
                    port,
                    encoder,
                    verifier,
                    rx,
                    frames.clone(),
                    counters.clone(),
                )?;
                None
            }
        };
        Ok(Self {
            tx,
            frames,
            direct: direct.map(Arc::new),
            counters,
        })
    }
}

fn count_rejected(counters: &LinkCounters, before: &DecodeStats, after: &DecodeStats) {
    let n = after.rejected_frames() - before.rejected_frames();
    if n > 0 {
        counters.rejected_in.fetch_add(n, Ordering::Relaxed);
    }
}

/// Binds `addr` and returns the socket for the link's tasks and a [`DirectSender`] on a
/// duplicate of the same descriptor (`fixed_peer` for udpout; udpin learns its peer).
fn udp_pair(
    addr: SocketAddr,
    fixed_peer: Option<SocketAddr>,
    encoder: &Encoder,
    direct_signer: Option<Arc<Signer>>,
    counters: &Arc<LinkCounters>,
) -> Result<(Arc<AsyncFd<UdpSocket>>, DirectSender), LinkError> {
    let open = |source| LinkError::Open {
        what: format!("udp {addr}"),
        source,
    };
    let socket = UdpSocket::bind(addr).map_err(open)?;
    // Non-blocking for tokio; the duplicate shares the flag, so a direct send never waits.
    socket.set_nonblocking(true).map_err(open)?;
    let dup = socket.try_clone().map_err(open)?;
    // Registered for reading only. tokio's own UdpSocket also asks for writability, and every
    // datagram sent on the descriptor (the direct sender's setpoints from the control thread
    // included) then woke the runtime's thread for nothing: most of its wake-ups on a mission
    // (docs/benchmarks.md). A UDP send does not wait for room (below).
    // SAFETY: the AsyncFd owns the socket, so its descriptor stays open and the same for
    // the AsyncFd's life (the duplicate above is another descriptor).
    let socket = unsafe { AsyncFd::register_with_interest(socket, Interest::READABLE) }
        .map_err(|e| open(e.into_parts().1))?;
    let peer = Arc::new(OnceLock::new());
    if let Some(p) = fixed_peer {
        let _ = peer.set(p);
    }
    let direct = DirectSender {
        socket: dup,
        peer,
        encoder: encoder.share_signed_by(direct_signer),
        counters: counters.clone(),
    };
    Ok((Arc::new(socket), direct))
}

/// True unless a signed link refuses the frame `raw` (counted).
fn accept(verifier: &mut Option<Verifier>, counters: &LinkCounters, raw: &[u8]) -> bool {
    let Some(v) = verifier else { return true };
    let ok = v.check(raw).is_ok();
    if !ok {
        counters.refused_in.fetch_add(1, Ordering::Relaxed);
    }
    ok
}

/// Tries of a UDP send that finds the socket's buffer full.
const SEND_TRIES: usize = 5;

#[allow(clippy::too_many_arguments)]
fn spawn_udp(
    socket: Arc<AsyncFd<UdpSocket>>,
    peer: Arc<OnceLock<SocketAddr>>,
    mut encoder: Encoder,
    mut verifier: Option<Verifier>,
    mut rx: mpsc::Receiver<MavMessage>,
    frames: broadcast::Sender<Frame>,
    counters: Arc<LinkCounters>,
) {
    let reader_socket = socket.clone();
    let reader_peer = peer.clone();
    let reader_counters = counters.clone();
    tokio::spawn(async move {
        let mut buf = vec![0u8; 2048];
        let mut stats = DecodeStats::default();
        loop {
            let Ok(mut ready) = reader_socket.readable().await else {
                return;
            };
            let (n, from) = match ready.try_io(|s| s.get_ref().recv_from(&mut buf)) {
                Ok(Ok(x)) => x,
                // Drained: wait for the next datagram.
                Err(_would_block) => continue,
                Ok(Err(e)) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                Ok(Err(_)) => return,
            };
            let before = stats;
            let mut accepted = false;
            decode_datagram_raw(&buf[..n], &mut stats, |f, raw| {
                if !accept(&mut verifier, &reader_counters, raw) {
                    return;
                }
                accepted = true;
                reader_counters.frames_in.fetch_add(1, Ordering::Relaxed);
                // No subscriber is fine: frames are then simply not needed.
                let _ = frames.send(f);
            });
            // The peer (udpin) is the first to send a frame this link accepts (on a signed
            // link, one signed with the key): noise or a forged frame cannot claim it. A
            // fixed peer (udpout) is already set.
            if accepted {
                let _ = reader_peer.set(from);
            }
            count_rejected(&reader_counters, &before, &stats);
        }
    });
    tokio::spawn(async move {
        let mut out = Vec::with_capacity(300);
        while let Some(msg) = rx.recv().await {
            let Some(&peer) = peer.get() else {
                counters.dropped_no_peer.fetch_add(1, Ordering::Relaxed);
                continue;
            };
            out.clear();
            encoder.encode(&msg, &mut out);
            // A datagram is sent whole or not at all: a full send buffer (never seen on
            // loopback) is retried a few times a millisecond apart, then the message is lost,
            // as a datagram on the wire can be.
            for _ in 0..SEND_TRIES {
                match socket.get_ref().send_to(&out, peer) {
                    Ok(_) => {
                        counters.frames_out.fetch_add(1, Ordering::Relaxed);
                        break;
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                        tokio::time::sleep(std::time::Duration::from_millis(1)).await;
                    }
                    Err(_) => break,
                }
            }
        }
    });
}

fn spawn_serial(
    port: std::fs::File,
    mut encoder: Encoder,
    mut verifier: Option<Verifier>,
    mut rx: mpsc::Receiver<MavMessage>,
    frames: broadcast::Sender<Frame>,
    counters: Arc<LinkCounters>,
) -> Result<(), LinkError> {
    use std::io::{Read, Write};
    let mut reader = port.try_clone().map_err(|source| LinkError::Open {
        what: "serial port (clone)".into(),
        source,
    })?;
    let mut writer = port;
    let reader_counters = counters.clone();
    // Blocking device I/O lives on its own threads, off the async runtime.
    std::thread::spawn(move || {
        let mut dec = StreamDecoder::new();
        let mut buf = [0u8; 512];
        loop {
            match reader.read(&mut buf) {
                Ok(0) => std::thread::sleep(std::time::Duration::from_millis(2)),
                Ok(n) => {
                    let before = dec.stats;
                    dec.push_raw(&buf[..n], |f, raw| {
                        if !accept(&mut verifier, &reader_counters, raw) {
                            return;
                        }
                        reader_counters.frames_in.fetch_add(1, Ordering::Relaxed);
                        let _ = frames.send(f);
                    });
                    let after = dec.stats;
                    count_rejected(&reader_counters, &before, &after);
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(_) => return,
            }
        }
    });
    tokio::spawn(async move {
        let (wtx, wrx) = std::sync::mpsc::channel::<Vec<u8>>();
        let wcounters = counters.clone();
        std::thread::spawn(move || {
            while let Ok(bytes) = wrx.recv() {
                if writer.write_all(&bytes).is_err() {
                    return;
                }
                wcounters.frames_out.fetch_add(1, Ordering::Relaxed);
            }
        });
        while let Some(msg) = rx.recv().await {
            let mut out = Vec::with_capacity(300);
            encoder.encode(&msg, &mut out);
            if wtx.send(out).is_err() {
                return;
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_urls() {
        assert_eq!(
            LinkUrl::parse("udpin:127.0.0.1:14540").ok(),
            Some(LinkUrl::UdpIn("127.0.0.1:14540".parse().expect("addr")))
        );
        assert_eq!(
            LinkUrl::parse("udpout://127.0.0.1:14580").ok(),
            Some(LinkUrl::UdpOut("127.0.0.1:14580".parse().expect("addr")))
        );
        assert_eq!(
            LinkUrl::parse("serial:/dev/ttyTHS1:921600").ok(),
            Some(LinkUrl::Serial {
                path: "/dev/ttyTHS1".into(),
                baud: 921_600
            })
        );
        for bad in [
            "",
            "tcp:1.2.3.4:5",
            "udpin:localhost",
            "serial:/dev/x:fast",
            "serial::57600",
            "serial:/dev/x:12345",
        ] {
            assert!(LinkUrl::parse(bad).is_err(), "{bad}");
        }
    }
}

#[cfg(test)]
mod serial_tests {
    use super::*;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};
    use std::io::{Read, Write};
    use std::os::fd::FromRawFd;
    use std::time::Duration;

    /// A pseudo-terminal pair: the master end plays the flight controller.
    fn openpty() -> (std::fs::File, String) {
        let mut master = 0;
        let mut slave = 0;
        let mut name = [0 as libc::c_char; 128];
        // SAFETY: openpty writes two descriptors and a NUL-terminated name into our buffers.
        let rc = unsafe {
            libc::openpty(
                &mut master,
                &mut slave,
                name.as_mut_ptr(),
                std::ptr::null(),
                std::ptr::null(),
            )
        };
        assert_eq!(rc, 0, "openpty");
        // SAFETY: `name` was NUL-terminated by openpty; the descriptors are ours to own.
        let path = unsafe { std::ffi::CStr::from_ptr(name.as_ptr()) }
            .to_string_lossy()
            .into_owned();
        // SAFETY: the slave stays open only until the link opens its own descriptor.
        unsafe { libc::close(slave) };
        // SAFETY: `master` is a fresh descriptor from openpty, owned by the File from here on.
        (unsafe { std::fs::File::from_raw_fd(master) }, path)
    }

    #[tokio::test]
    async fn serial_link_over_a_pty() {
        let (mut master, path) = openpty();
        let link = Link::open(&format!("serial:{path}:57600"), 1, 191)
            .await
            .expect("open pty");
        let mut frames = link.subscribe();
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0x0304_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        });
        let mut bytes = vec![0x55, 0xAA]; // line noise before the frame
        Encoder::new(1, 1).encode(&hb, &mut bytes);
        // Split across writes, as a UART delivers it.
        master.write_all(&bytes[..7]).expect("write");
        master.flush().expect("flush");
        tokio::time::sleep(Duration::from_millis(20)).await;
        master.write_all(&bytes[7..]).expect("write");
        let got = tokio::time::timeout(Duration::from_secs(2), frames.recv())
            .await
            .expect("frame in time")
            .expect("frame");
        assert_eq!(got.msg, hb);
        // And the other way: what the link sends appears on the wire.
        link.send(hb.clone()).await.expect("send");
        let mut buf = [0u8; 64];
        let n = tokio::task::spawn_blocking(move || master.read(&mut buf).map(|n| (n, buf)))
            .await
            .expect("join")
            .expect("read");
        let (n, buf) = n;
        assert_eq!(buf[0], 0xFD, "MAVLink 2 frame");
        assert!(n >= 12);
    }
}
