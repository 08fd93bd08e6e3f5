//! MAVLink 2 message signing (the standard scheme, mavlink.io "Message signing"): a 32-byte
//! secret key shared by both ends, a link id, and a 48-bit timestamp in 10 us units since
//! 2015-01-01 that increases with every frame a link sends.
//!
//! A signed frame sets incompatibility flag 0x01 (covered by the CRC) and carries 13 more
//! bytes: the link id, the timestamp and the first 6 bytes of
//! `SHA-256(key || frame up to and including the timestamp)`. The receiver accepts a frame
//! only if the signature matches and its timestamp is newer than the last one of the same
//! stream (link id, system, component); a new stream must not be more than a minute older than
//! the newest timestamp seen. That rejects forged frames and replayed ones.
//!
//! Written here rather than through the `mavlink` crate's signing feature: the crate's signer
//! gives two frames of one 10 us tick the same timestamp, which its own verifier then rejects
//! as a replay, and it keeps its state behind a mutex. Interoperability is checked against
//! pymavlink's signing (`tests/py/signing_peer.py`).

use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

/// Bytes a signature adds to a frame.
pub const SIGNATURE_LEN: usize = 13;
const STX_V2: u8 = 0xFD;
const HEADER_LEN: usize = 10;
const INCOMPAT_SIGNED: u8 = 0x01;
/// 2015-01-01T00:00:00Z in Unix seconds.
const EPOCH_2015_S: u64 = 1_420_070_400;
/// A new stream may start at most this much older than the newest timestamp seen (1 minute).
const NEW_STREAM_WINDOW: u64 = 6_000_000;

/// A 32-byte secret key.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret.
        f.write_str("SigningKey(..)")
    }
}

/// Why a key file was refused.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum KeyError {
    /// The file could not be read.
    #[error("signing key {path}: {source}")]
    Io {
        /// Path.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// Someone other than the owner may read or write the file.
    #[error("signing key {path}: mode {mode:o} lets others than its owner read or write it; run `chmod 600 {path}`")]
    Permissions {
        /// Path.
        path: String,
        /// The file's permission bits.
        mode: u32,
    },
    /// The file does not hold 64 hexadecimal digits.
    #[error("signing key {path}: expected 64 hexadecimal digits (32 bytes), {reason}")]
    Format {
        /// Path.
        path: String,
        /// What is wrong.
        reason: &'static str,
    },
}

impl SigningKey {
    /// The key from its 32 bytes.
    pub fn from_bytes(bytes: [u8; 32]) -> Self {
        Self(bytes)
    }

    /// The key as 64 lowercase hexadecimal digits (for provisioning files).
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Parses 64 hexadecimal digits (surrounding whitespace allowed).
    ///
    /// # Errors
    /// The reason, for [`KeyError::Format`].
    pub fn from_hex(text: &str) -> Result<Self, &'static str> {
        let t = text.trim();
        if t.len() != 64 {
            return Err("wrong length");
        }
        if !t.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err("not hexadecimal");
        }
        let mut out = [0u8; 32];
        for (i, o) in out.iter_mut().enumerate() {
            *o = u8::from_str_radix(t.get(2 * i..2 * i + 2).ok_or("not ASCII")?, 16)
                .map_err(|_| "not hexadecimal")?;
        }
        Ok(Self(out))
    }

    /// Reads a key file: 64 hexadecimal digits, readable and writable by its owner only.
    ///
    /// # Errors
    /// [`KeyError`] naming the file and what is wrong.
    pub fn from_file(path: &Path) -> Result<Self, KeyError> {
        use std::os::unix::fs::PermissionsExt;
        let name = path.display().to_string();
        let io = |source| KeyError::Io {
            path: name.clone(),
            source,
        };
        let meta = std::fs::metadata(path).map_err(io)?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(KeyError::Permissions { path: name, mode });
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        Self::from_hex(&text).map_err(|reason| KeyError::Format { path: name, reason })
    }
}

/// The current time in signing units (10 us since 2015-01-01).
pub fn now_timestamp() -> u64 {
    let d = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default();
    (d.as_micros() as u64 / 10).saturating_sub(EPOCH_2015_S * 100_000)
}

fn signature(key: &SigningKey, signed_part: &[u8]) -> [u8; 6] {
    let mut h = Sha256::new();
    h.update(key.0);
    h.update(signed_part);
    let d = h.finalize();
    let mut out = [0u8; 6];
    out.copy_from_slice(&d[..6]);
    out
}

/// Signs the frames one link sends. Lock-free: the timestamp is an atomic that only grows.
#[derive(Debug)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    last: AtomicU64,
}

impl Signer {
    /// A signer for link `link_id`.
    pub fn new(key: SigningKey, link_id: u8) -> Self {
        Self {
            key,
            link_id,
            last: AtomicU64::new(0),
        }
    }

    /// A timestamp newer than any this signer gave before, and not behind the clock.
    fn next_timestamp(&self) -> u64 {
        let now = now_timestamp();
        let mut prev = self.last.load(Ordering::Relaxed);
        loop {
            let next = now.max(prev + 1);
            match self
                .last
                .compare_exchange_weak(prev, next, Ordering::Relaxed, Ordering::Relaxed)
            {
                Ok(_) => return next,
                Err(p) => prev = p,
            }
        }
    }

    /// Turns the unsigned MAVLink 2 frame in `frame[..len]` into a signed one, in place: sets
    /// the flag, recomputes the CRC with `crc_extra`, appends the 13 signature bytes. Returns
    /// the new length, or None if `frame` is not an unsigned v2 frame of that length or has
    /// no room.
    pub fn sign_in_place(&self, frame: &mut [u8], len: usize, crc_extra: u8) -> Option<usize> {
        if len < HEADER_LEN + 2
            || frame.len() < len
            || frame.first() != Some(&STX_V2)
            || frame[2] != 0
        {
            return None;
        }
        let payload_len = usize::from(frame[1]);
        if len != HEADER_LEN + payload_len + 2 || frame.len() < len + SIGNATURE_LEN {
            return None;
        }
        frame[2] = INCOMPAT_SIGNED;
        let crc_at = HEADER_LEN + payload_len;
        let crc = mavlink::calculate_crc(&frame[1..crc_at], crc_extra);
        frame[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        let ts = self.next_timestamp();
        frame[len] = self.link_id;
        frame[len + 1..len + 7].copy_from_slice(&ts.to_le_bytes()[..6]);
        let sig = signature(&self.key, &frame[..len + 7]);
        frame[len + 7..len + SIGNATURE_LEN].copy_from_slice(&sig);
        Some(len + SIGNATURE_LEN)
    }
}

/// Why a frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// Not signed (or MAVLink 1, which cannot be).
    Unsigned,
    /// The signature does not match the key.
    BadSignature,
    /// Its timestamp is not newer than the last of its stream, or a new stream is too old.
    Replayed,
}

/// What a [`Verifier`] has refused so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct VerifyStats {
    /// Frames accepted with a good signature.
    pub accepted: u64,
    /// Unsigned frames accepted because unsigned frames are allowed.
    pub accepted_unsigned: u64,
    /// Unsigned frames refused.
    pub unsigned: u64,
    /// Frames whose signature did not match.
    pub bad_signature: u64,
    /// Replayed or stale frames.
    pub replayed: u64,
}

impl VerifyStats {
    /// Frames refused for any reason.
    pub fn refused(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replayed
    }
}

/// Checks the frames one receiver gets, per stream.
#[derive(Debug)]
pub struct Verifier {
    key: SigningKey,
    allow_unsigned: bool,
    streams: HashMap<(u8, u8, u8), u64>,
    newest: u64,
    /// Counters.
    pub stats: VerifyStats,
}

impl Verifier {
    /// A verifier with `key`; `allow_unsigned` accepts unsigned frames (counted apart).
    pub fn new(key: SigningKey, allow_unsigned: bool) -> Self {
        Self {
            key,
            allow_unsigned,
            streams: HashMap::new(),
            newest: 0,
            stats: VerifyStats::default(),
        }
    }

    /// Checks one whole frame as it came off the wire (CRC already checked).
    ///
    /// # Errors
    /// The [`Refusal`], also counted in [`Verifier::stats`].
    pub fn check(&mut self, raw: &[u8]) -> Result<(), Refusal> {
        let signed = raw.first() == Some(&STX_V2)
            && raw.len() > HEADER_LEN + SIGNATURE_LEN
            && raw[2] & INCOMPAT_SIGNED != 0;
        if !signed {
            if self.allow_unsigned {
                self.stats.accepted_unsigned += 1;
                return Ok(());
            }
            self.stats.unsigned += 1;
            return Err(Refusal::Unsigned);
        }
        let sig_at = raw.len() - SIGNATURE_LEN;
        let link_id = raw[sig_at];
        let mut ts_bytes = [0u8; 8];
        ts_bytes[..6].copy_from_slice(&raw[sig_at + 1..sig_at + 7]);
        let ts = u64::from_le_bytes(ts_bytes);
        if signature(&self.key, &raw[..sig_at + 7]) != raw[sig_at + 7..] {
            self.stats.bad_signature += 1;
            return Err(Refusal::BadSignature);
        }
        let stream = (link_id, raw[5], raw[6]);
        let newest = self.newest.max(now_timestamp());
        let fresh = match self.streams.get(&stream) {
            Some(&last) => ts > last,
            None => ts + NEW_STREAM_WINDOW >= newest,
        };
        if !fresh {
            self.stats.replayed += 1;
            return Err(Refusal::Replayed);
        }
        self.streams.insert(stream, ts);
        self.newest = newest.max(ts);
        self.stats.accepted += 1;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{MavMessage, HEARTBEAT_DATA};
    use mavlink::{MavHeader, Message};

    /// The longest MAVLink 2 frame: 10 header bytes, 255 of payload, CRC, 13 of signature.
    const FRAME_MAX: usize = 280;

    fn key() -> SigningKey {
        SigningKey::from_bytes(core::array::from_fn(|i| i as u8 * 7 + 1))
    }

    /// An unsigned frame as the mavlink crate writes it, not our codec (which signs through
    /// this module; tests/signing_pymavlink.rs checks the pair against pymavlink); returns its
    /// length.
    fn frame_into(msg: &MavMessage, buf: &mut [u8]) -> usize {
        let mut w: &mut [u8] = buf;
        let room = w.len();
        let header = MavHeader {
            system_id: 5,
            component_id: 1,
            sequence: 0,
        };
        mavlink::write_v2_msg(&mut w, header, msg).expect("write");
        room - w.len()
    }

    /// The frame's CRC checks, over the header with its flags and the payload.
    fn crc_ok(frame: &[u8], msg_id: u32) -> bool {
        let len = frame[1] as usize;
        let crc = u16::from_le_bytes([frame[10 + len], frame[11 + len]]);
        mavlink::calculate_crc(&frame[1..10 + len], MavMessage::extra_crc(msg_id)) == crc
    }

    fn signed_heartbeat(signer: &Signer) -> Vec<u8> {
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let mut buf = [0u8; FRAME_MAX];
        let n = frame_into(&msg, &mut buf);
        let extra = MavMessage::extra_crc(msg.message_id());
        let n = signer.sign_in_place(&mut buf, n, extra).expect("sign");
        buf[..n].to_vec()
    }

    #[test]
    fn a_signed_frame_decodes_and_verifies_once() {
        let signer = Signer::new(key(), 3);
        let frame = signed_heartbeat(&signer);
        assert_eq!(frame[2] & 1, 1, "the signed flag");
        assert!(crc_ok(&frame, 0), "the CRC covers the signed flag");
        let mut v = Verifier::new(key(), false);
        assert_eq!(v.check(&frame), Ok(()));
        assert_eq!(
            v.check(&frame),
            Err(Refusal::Replayed),
            "the same frame again"
        );
        // Two frames in the same 10 us tick still both pass: the timestamp grows by one.
        let a = signed_heartbeat(&signer);
        let b = signed_heartbeat(&signer);
        assert_eq!(v.check(&a), Ok(()));
        assert_eq!(v.check(&b), Ok(()));
        assert_eq!(v.stats.accepted, 3);
        assert_eq!(v.stats.replayed, 1);
    }

    #[test]
    fn wrong_keys_tampering_and_unsigned_frames_are_refused() {
        let frame = signed_heartbeat(&Signer::new(key(), 0));
        let mut other = Verifier::new(SigningKey::from_bytes([9; 32]), false);
        assert_eq!(other.check(&frame), Err(Refusal::BadSignature));
        let mut v = Verifier::new(key(), false);
        let mut t = frame.clone();
        t[12] ^= 0x40; // a payload byte
        assert_eq!(v.check(&t), Err(Refusal::BadSignature));
        let mut buf = [0u8; FRAME_MAX];
        let n = frame_into(&MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()), &mut buf);
        let unsigned = buf[..n].to_vec();
        assert_eq!(v.check(&unsigned), Err(Refusal::Unsigned));
        let mut lenient = Verifier::new(key(), true);
        assert_eq!(lenient.check(&unsigned), Ok(()));
        assert_eq!(lenient.stats.accepted_unsigned, 1);
        assert_eq!(v.stats.refused(), 2);
    }

    #[test]
    fn a_new_stream_older_than_a_minute_is_refused() {
        let mut v = Verifier::new(key(), false);
        let signer = Signer::new(key(), 1);
        // Pretend the signer's clock is two minutes behind.
        signer
            .last
            .store(now_timestamp() - 12_000_000, Ordering::Relaxed);
        let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
        let mut buf = [0u8; FRAME_MAX];
        let n = frame_into(&msg, &mut buf);
        let n = signer.sign_in_place(&mut buf, n, 50).expect("sign");
        // Timestamps never go back, so this one is "now" again: fresh.
        assert_eq!(v.check(&buf[..n]), Ok(()));
        // A frame signed with an old timestamp by hand.
        let mut old = buf[..n].to_vec();
        let ts = (now_timestamp() - 12_000_000).to_le_bytes();
        let sig_at = old.len() - SIGNATURE_LEN;
        old[sig_at] = 2; // another link: a new stream
        old[sig_at + 1..sig_at + 7].copy_from_slice(&ts[..6]);
        let s = signature(&key(), &old[..sig_at + 7]);
        old[sig_at + 7..].copy_from_slice(&s);
        assert_eq!(v.check(&old), Err(Refusal::Replayed));
    }

    #[test]
    fn key_files_must_be_private_and_well_formed() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("sign-keys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("k");
        std::fs::write(&p, format!("{}\n", key().to_hex())).expect("write");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let e = SigningKey::from_file(&p).expect_err("world-readable");
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        assert_eq!(SigningKey::from_file(&p).expect("private key"), key());
        std::fs::write(&p, "abc").expect("write");
        assert!(SigningKey::from_file(&p).is_err());
        std::fs::write(&p, "zz".repeat(32)).expect("write");
        assert!(SigningKey::from_file(&p).is_err());
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(format!("{:?}", key()), "SigningKey(..)");
    }
}
