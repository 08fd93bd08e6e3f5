//! Our MAVLink 2 signing against pymavlink's, both ways: frames pymavlink signs pass our
//! verifier (and its replay is refused), frames we sign pass pymavlink's receiver, and frames
//! signed with another key, tampered with or unsigned are refused by both.

use mavlink::dialects::common::{MavMessage, HEARTBEAT_DATA};
use mavlink_bridge::codec::{decode_datagram_verified, Encoder, MAX_FRAME_LEN};
use mavlink_bridge::signing::{Refusal, Signer, SigningKey, Verifier};
use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::Arc;

fn peer() -> Command {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let mut c = Command::new(python);
    c.arg(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../tests/py/signing_peer.py"
    ));
    c
}

fn key() -> SigningKey {
    SigningKey::from_bytes(core::array::from_fn(|i| (i as u8).wrapping_mul(29) ^ 0x5A))
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len() / 2)
        .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).expect("hex"))
        .collect()
}

#[test]
fn pymavlink_signed_frames_verify_here_and_a_replay_does_not() {
    let out = peer()
        .args(["sign", &key().to_hex(), "5"])
        .output()
        .expect("python3 runs the signing peer");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let frames: Vec<Vec<u8>> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(unhex)
        .collect();
    assert_eq!(frames.len(), 6, "five frames and a replay of the first");
    let mut v = Verifier::new(key(), false);
    let mut results = Vec::new();
    for f in &frames {
        let got = std::cell::Cell::new(None);
        decode_datagram_verified(
            f,
            &mut Default::default(),
            &mut v,
            |_| got.set(Some(Ok(()))),
            |_, r| got.set(Some(Err(r))),
        );
        results.push(got.get().expect("one frame per line"));
    }
    assert_eq!(results[..5], [Ok(()); 5]);
    assert_eq!(results[5], Err(Refusal::Replayed));
    let mut wrong = Verifier::new(SigningKey::from_bytes([3; 32]), false);
    assert_eq!(wrong.check(&frames[0]), Err(Refusal::BadSignature));
}

#[test]
fn frames_signed_here_verify_in_pymavlink() {
    let enc = Encoder::new(9, 1).signed(Arc::new(Signer::new(key(), 4)));
    let msg = MavMessage::HEARTBEAT(HEARTBEAT_DATA::default());
    let mut lines = Vec::new();
    for _ in 0..4 {
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = enc.encode_into(&msg, &mut buf).expect("encode");
        lines.push(buf[..n].to_vec());
    }
    // Tampered (a payload byte), signed with another key, and unsigned.
    let mut tampered = lines[0].clone();
    tampered[11] ^= 1;
    let other =
        Encoder::new(9, 1).signed(Arc::new(Signer::new(SigningKey::from_bytes([8; 32]), 4)));
    let mut buf = [0u8; MAX_FRAME_LEN];
    let n = other.encode_into(&msg, &mut buf).expect("encode");
    let mut plain = Vec::new();
    Encoder::new(9, 1).encode(&msg, &mut plain);
    lines.extend([tampered, buf[..n].to_vec(), plain]);
    let text: String = lines.iter().map(|l| hex(l) + "\n").collect();
    let mut child = peer()
        .args(["verify", &key().to_hex()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 runs the signing peer");
    child
        .stdin
        .take()
        .expect("stdin")
        .write_all(text.as_bytes())
        .expect("write");
    let out = child.wait_with_output().expect("peer output");
    let verdicts: Vec<String> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(str::to_string)
        .collect();
    assert_eq!(
        verdicts,
        ["ok", "ok", "ok", "ok", "refused", "refused", "refused"],
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}
