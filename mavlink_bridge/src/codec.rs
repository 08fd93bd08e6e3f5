//! MAVLink frame codec: decodes datagrams or byte streams into messages, counting what it rejects.
//!
//! We frame by hand instead of using the `mavlink` crate's readers because those skip bad
//! frames silently; a vehicle endpoint must count garbage, bad CRCs and truncated frames.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;

use crate::signing::{Refusal, Signer, Verifier};

const STX_V1: u8 = 0xFE;
const STX_V2: u8 = 0xFD;
const V1_HEADER_LEN: usize = 6;
const V2_HEADER_LEN: usize = 10;
const CHECKSUM_LEN: usize = 2;
const SIGNATURE_LEN: usize = 13;
const INCOMPAT_SIGNED: u8 = 0x01;
/// The longest MAVLink 2 frame: header, 255 bytes of payload, CRC, signature (a stream buffer
/// holding more than this without a frame is noise).
pub const MAX_FRAME_LEN: usize = V2_HEADER_LEN + 255 + CHECKSUM_LEN + SIGNATURE_LEN;

/// A decoded, CRC-checked MAVLink message with its header.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// System id, component id and sequence number of the sender.
    pub header: MavHeader,
    /// Wire version the frame arrived in.
    pub version: MavlinkVersion,
    /// The message itself.
    pub msg: MavMessage,
}

/// Counters of what the decoder accepted and rejected.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeStats {
    /// Frames that passed the CRC and parsed.
    pub frames_ok: u64,
    /// Frames whose checksum did not match.
    pub bad_crc: u64,
    /// Frames cut short by the end of a datagram.
    pub truncated: u64,
    /// Bytes skipped outside any valid frame.
    pub garbage_bytes: u64,
    /// Frames with a valid layout but an id this dialect does not know.
    pub unknown_msg: u64,
    /// Frames that passed the CRC but whose payload did not parse, or with unsupported flags.
    pub malformed: u64,
}

impl DecodeStats {
    /// Total number of rejected frames (garbage bytes not included).
    pub fn rejected_frames(&self) -> u64 {
        self.bad_crc + self.truncated + self.unknown_msg + self.malformed
    }
}

/// Outcome of trying to decode one frame at the start of a buffer.
enum Attempt {
    /// A frame was decoded; it used this many bytes.
    Frame(Box<Frame>, usize),
    /// A well-formed frame that we reject (counted); skip this many bytes.
    Rejected(usize),
    /// The start byte was not a frame start; skip one byte.
    NotAFrame,
    /// More bytes are needed to decide.
    Incomplete,
}

fn try_frame(buf: &[u8], stats: &mut DecodeStats) -> Attempt {
    match buf.first() {
        Some(&STX_V2) => try_v2(buf, stats),
        Some(&STX_V1) => try_v1(buf, stats),
        Some(_) => Attempt::NotAFrame,
        None => Attempt::Incomplete,
    }
}

fn try_v2(buf: &[u8], stats: &mut DecodeStats) -> Attempt {
    if buf.len() < V2_HEADER_LEN {
        return Attempt::Incomplete;
    }
    let len = usize::from(buf[1]);
    let incompat = buf[2];
    if incompat & !INCOMPAT_SIGNED != 0 {
        // Unknown incompatibility flags: per the spec the frame must be dropped. Treat the byte
        // as garbage so a stray 0xFD inside noise does not swallow real frames behind it.
        return Attempt::NotAFrame;
    }
    let signed = incompat & INCOMPAT_SIGNED != 0;
    let total = V2_HEADER_LEN + len + CHECKSUM_LEN + if signed { SIGNATURE_LEN } else { 0 };
    if buf.len() < total {
        return Attempt::Incomplete;
    }
    let msgid = u32::from(buf[7]) | (u32::from(buf[8]) << 8) | (u32::from(buf[9]) << 16);
    let payload = &buf[V2_HEADER_LEN..V2_HEADER_LEN + len];
    let crc_at = V2_HEADER_LEN + len;
    let crc = u16::from_le_bytes([buf[crc_at], buf[crc_at + 1]]);
    let header = MavHeader {
        system_id: u32::from(buf[5]),
        component_id: buf[6],
        sequence: buf[4],
    };
    finish(
        &buf[1..crc_at],
        crc,
        msgid,
        payload,
        header,
        MavlinkVersion::V2,
        total,
        stats,
    )
}

fn try_v1(buf: &[u8], stats: &mut DecodeStats) -> Attempt {
    if buf.len() < V1_HEADER_LEN {
        return Attempt::Incomplete;
    }
    let len = usize::from(buf[1]);
    let total = V1_HEADER_LEN + len + CHECKSUM_LEN;
    if buf.len() < total {
        return Attempt::Incomplete;
    }
    let msgid = u32::from(buf[5]);
    let payload = &buf[V1_HEADER_LEN..V1_HEADER_LEN + len];
    let crc_at = V1_HEADER_LEN + len;
    let crc = u16::from_le_bytes([buf[crc_at], buf[crc_at + 1]]);
    let header = MavHeader {
        system_id: u32::from(buf[3]),
        component_id: buf[4],
        sequence: buf[2],
    };
    finish(
        &buf[1..crc_at],
        crc,
        msgid,
        payload,
        header,
        MavlinkVersion::V1,
        total,
        stats,
    )
}

#[allow(clippy::too_many_arguments)]
fn finish(
    crc_span: &[u8],
    crc: u16,
    msgid: u32,
    payload: &[u8],
    header: MavHeader,
    version: MavlinkVersion,
    total: usize,
    stats: &mut DecodeStats,
) -> Attempt {
    if !is_known_id(msgid) {
        // Without the id's CRC_EXTRA we cannot tell a foreign message from noise; skip one
        // byte so a real frame hidden behind a false start is still found.
        if crc_matches_any_extra(crc_span, crc) {
            stats.unknown_msg += 1;
            return Attempt::Rejected(total);
        }
        return Attempt::NotAFrame;
    }
    let extra = MavMessage::extra_crc(msgid);
    if mavlink::calculate_crc(crc_span, extra) != crc {
        stats.bad_crc += 1;
        // The start byte may have been noise; resume scanning right after it.
        return Attempt::Rejected(1);
    }
    match MavMessage::parse(version, msgid, payload) {
        Ok(msg) => {
            stats.frames_ok += 1;
            Attempt::Frame(
                Box::new(Frame {
                    header,
                    version,
                    msg,
                }),
                total,
            )
        }
        Err(_) => {
            stats.malformed += 1;
            Attempt::Rejected(total)
        }
    }
}

fn is_known_id(msgid: u32) -> bool {
    // The dialect reports unknown ids as a parse error on an empty payload; an empty payload
    // of a known id is valid in MAVLink 2 (trailing zeros are truncated).
    !matches!(
        MavMessage::parse(MavlinkVersion::V2, msgid, &[]),
        Err(mavlink::error::ParserError::UnknownMessage { .. })
    )
}

fn crc_matches_any_extra(crc_span: &[u8], crc: u16) -> bool {
    (0..=u8::MAX).any(|extra| mavlink::calculate_crc(crc_span, extra) == crc)
}

/// Decodes every frame in one UDP datagram; a frame cut off by the datagram's end is counted
/// as truncated. Never panics, whatever the bytes.
pub fn decode_datagram(buf: &[u8], stats: &mut DecodeStats, mut on_frame: impl FnMut(Frame)) {
    decode_datagram_raw(buf, stats, |f, _| on_frame(f));
}

/// As [`decode_datagram`], passing only the frames that `verifier` accepts (signed with its
/// key, not replayed; unsigned ones if it allows them) and each refusal with the frame's
/// header to `on_refused`.
pub fn decode_datagram_verified(
    buf: &[u8],
    stats: &mut DecodeStats,
    verifier: &mut Verifier,
    mut on_frame: impl FnMut(Frame),
    mut on_refused: impl FnMut(&Frame, Refusal),
) {
    decode_datagram_raw(buf, stats, |f, raw| match verifier.check(raw) {
        Ok(()) => on_frame(f),
        Err(r) => on_refused(&f, r),
    });
}

/// [`decode_datagram_verified`] with a verifier, [`decode_datagram`] without one (an unsigned
/// link checks nothing, and takes signed frames too).
pub fn decode_checked(
    buf: &[u8],
    stats: &mut DecodeStats,
    verifier: Option<&mut Verifier>,
    on_frame: impl FnMut(Frame),
    on_refused: impl FnMut(&Frame, Refusal),
) {
    match verifier {
        Some(v) => decode_datagram_verified(buf, stats, v, on_frame, on_refused),
        None => decode_datagram(buf, stats, on_frame),
    }
}

/// As [`decode_datagram`], with each frame's bytes as they came (for signature checks).
pub fn decode_datagram_raw(
    buf: &[u8],
    stats: &mut DecodeStats,
    mut on_frame: impl FnMut(Frame, &[u8]),
) {
    let mut at = 0;
    // A frame start whose claimed length runs past the datagram is either a truncated frame
    // or a 0xFD/0xFE inside noise; keep scanning and call it truncated only if nothing follows.
    let mut pending_truncated = false;
    while at < buf.len() {
        match try_frame(&buf[at..], stats) {
            Attempt::Frame(frame, used) => {
                pending_truncated = false;
                on_frame(*frame, &buf[at..at + used]);
                at += used;
            }
            Attempt::Rejected(skip) => {
                pending_truncated = false;
                at += skip;
            }
            Attempt::NotAFrame => {
                stats.garbage_bytes += 1;
                at += 1;
            }
            Attempt::Incomplete => {
                pending_truncated = true;
                stats.garbage_bytes += 1;
                at += 1;
            }
        }
    }
    if pending_truncated {
        stats.truncated += 1;
    }
}

/// Incremental decoder for byte streams (serial), where frames may span reads.
#[derive(Debug, Default)]
pub struct StreamDecoder {
    buf: Vec<u8>,
    /// Counters of accepted and rejected frames.
    pub stats: DecodeStats,
}

impl StreamDecoder {
    /// Creates an empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends bytes and calls `on_frame` for every frame completed by them.
    pub fn push(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Frame)) {
        self.push_raw(bytes, |f, _| on_frame(f));
    }

    /// As [`StreamDecoder::push`], with each frame's bytes as they came (for signatures).
    pub fn push_raw(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Frame, &[u8])) {
        self.buf.extend_from_slice(bytes);
        let mut at = 0;
        while at < self.buf.len() {
            match try_frame(&self.buf[at..], &mut self.stats) {
                Attempt::Frame(frame, used) => {
                    on_frame(*frame, &self.buf[at..at + used]);
                    at += used;
                }
                Attempt::Rejected(skip) => at += skip,
                Attempt::NotAFrame => {
                    self.stats.garbage_bytes += 1;
                    at += 1;
                }
                Attempt::Incomplete => break,
            }
        }
        self.buf.drain(..at);
        if self.buf.len() > MAX_FRAME_LEN {
            // Cannot happen for a valid frame; drop the oldest byte to guarantee progress.
            self.stats.garbage_bytes += 1;
            self.buf.remove(0);
        }
    }
}

/// Serialises messages as MAVLink 2 with one sender identity and a per-link sequence number.
#[derive(Debug)]
pub struct Encoder {
    system_id: u8,
    component_id: u8,
    /// Shared with the encoders made by [`Encoder::share`]: one sequence per link.
    sequence: Arc<AtomicU8>,
    /// Signs every frame when set (shared likewise: one timestamp per link).
    signer: Option<Arc<Signer>>,
}

impl Encoder {
    /// Creates an encoder that sends as `system_id`/`component_id`, sequence starting at 0.
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self {
            system_id,
            component_id,
            sequence: Arc::new(AtomicU8::new(0)),
            signer: None,
        }
    }

    /// The same encoder, signing every frame with `signer`.
    pub fn signed(mut self, signer: Arc<Signer>) -> Self {
        self.signer = Some(signer);
        self
    }

    /// As [`Encoder::share`], signing with `signer` instead (a second sender on one link needs
    /// its own signing stream, a link id of its own: two senders drawing timestamps from one
    /// signer can put frames on the wire out of timestamp order, which a receiver refuses).
    pub fn share_signed_by(&self, signer: Option<Arc<Signer>>) -> Self {
        Self {
            signer,
            ..self.share()
        }
    }

    /// An encoder for the same link that counts the same sequence (lock-free), so frames
    /// sent from two threads still number one after the other.
    pub fn share(&self) -> Self {
        Self {
            system_id: self.system_id,
            component_id: self.component_id,
            sequence: self.sequence.clone(),
            signer: self.signer.clone(),
        }
    }

    fn next_header(&self) -> MavHeader {
        MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence.fetch_add(1, Ordering::Relaxed),
        }
    }

    /// Appends one MAVLink 2 frame for `msg` to `out` and advances the sequence number.
    pub fn encode(&mut self, msg: &MavMessage, out: &mut Vec<u8>) {
        let mut buf = [0u8; MAX_FRAME_LEN];
        if let Some(n) = self.encode_into(msg, &mut buf) {
            out.extend_from_slice(&buf[..n]);
        }
    }

    /// Writes one MAVLink 2 frame for `msg` into `buf` without allocating (signed when the
    /// encoder signs); returns its length, or None (and the sequence still advances) if `buf`
    /// is too short. [`MAX_FRAME_LEN`] bytes always do.
    pub fn encode_into(&self, msg: &MavMessage, buf: &mut [u8]) -> Option<usize> {
        let mut w: &mut [u8] = buf;
        let room = w.len();
        mavlink::write_v2_msg(&mut w, self.next_header(), msg).ok()?;
        let n = room - w.len();
        match &self.signer {
            None => Some(n),
            Some(s) => s.sign_in_place(buf, n, MavMessage::extra_crc(msg.message_id())),
        }
    }

    /// Sequence number the next frame will carry.
    pub fn next_sequence(&self) -> u8 {
        self.sequence.load(Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavAutopilot, MavModeFlag, MavState, MavType, HEARTBEAT_DATA};

    fn heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0x0006_0000,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_STANDBY,
            mavlink_version: 3,
        })
    }

    fn decode_all(buf: &[u8]) -> (Vec<Frame>, DecodeStats) {
        let mut stats = DecodeStats::default();
        let mut frames = Vec::new();
        decode_datagram(buf, &mut stats, |f| frames.push(f));
        (frames, stats)
    }

    #[test]
    fn round_trip_counts_sequence() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = Vec::new();
        enc.encode(&heartbeat(), &mut buf);
        enc.encode(&heartbeat(), &mut buf);
        let (frames, stats) = decode_all(&buf);
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].header.sequence, 0);
        assert_eq!(frames[1].header.sequence, 1);
        assert_eq!(frames[0].msg, heartbeat());
        assert_eq!(stats.rejected_frames(), 0);
    }

    #[test]
    fn bad_crc_is_counted_and_next_frame_survives() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = Vec::new();
        enc.encode(&heartbeat(), &mut buf);
        let first_len = buf.len();
        buf[first_len - 1] ^= 0xFF;
        enc.encode(&heartbeat(), &mut buf);
        let (frames, stats) = decode_all(&buf);
        assert_eq!(frames.len(), 1);
        assert_eq!(stats.bad_crc, 1);
    }

    #[test]
    fn truncated_and_garbage_never_panic() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = vec![0x00, 0xFD, 0x01];
        enc.encode(&heartbeat(), &mut buf);
        let cut = buf.len() - 3;
        let (frames, stats) = decode_all(&buf[..cut]);
        assert!(frames.is_empty());
        assert!(stats.truncated >= 1);
        // Every prefix and a pseudo-random byte soup decode without panicking.
        for n in 0..buf.len() {
            let _ = decode_all(&buf[..n]);
        }
        let mut x: u32 = 12345;
        let soup: Vec<u8> = (0..4096)
            .map(|_| {
                x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
                (x >> 16) as u8
            })
            .collect();
        let _ = decode_all(&soup);
    }

    #[test]
    fn stream_decoder_joins_split_frames() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = Vec::new();
        enc.encode(&heartbeat(), &mut buf);
        let mut dec = StreamDecoder::new();
        let mut n = 0;
        for chunk in buf.chunks(3) {
            dec.push(chunk, |_| n += 1);
        }
        assert_eq!(n, 1);
    }
}
