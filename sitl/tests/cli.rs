//! The `sitl` binary: starts on PX4's ports, answers, and stops cleanly on Ctrl-C (SIGINT).

use std::io::Write;
use std::net::UdpSocket;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn binary_streams_heartbeat_and_stops_on_sigint() {
    let instance = 17u16;
    // Listen where PX4's offboard link sends for this instance.
    let sock = UdpSocket::bind(("127.0.0.1", 14540 + instance)).expect("bind");
    sock.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    let mut child = Command::new(env!("CARGO_BIN_EXE_sitl"))
        .args(["--instance", &instance.to_string()])
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn sitl");
    let mut buf = [0u8; 512];
    let (n, from) = sock.recv_from(&mut buf).expect("telemetry arrives");
    assert!(n > 10);
    assert_eq!(
        from.port(),
        14580 + instance,
        "sent from the PX4 listen port"
    );
    let pid = i32::try_from(child.id()).expect("pid");
    // SAFETY: sending SIGINT to our own child process.
    unsafe {
        libc::kill(pid, libc::SIGINT);
    }
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().expect("wait") {
            break s;
        }
        assert!(
            start.elapsed() < Duration::from_secs(5),
            "did not stop on SIGINT"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "clean exit, got {status}");
}

#[test]
fn bad_map_file_is_rejected_naming_the_field() {
    let dir = std::env::temp_dir().join(format!("sitl-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("bad.toml");
    let mut f = std::fs::File::create(&path).expect("file");
    writeln!(
        f,
        "name = \"bad\"\nfloor_height_m = 0.0\n[[boxes]]\nname = \"b\"\nkind = \"wall\"\nmin_m = [0.0, 0.0, 0.0]\nmax_m = [1.0, -1.0, 1.0]\n[[starts]]\nname = \"s\"\npos_m = [5.0, 5.0]"
    )
    .expect("write");
    let out = Command::new(env!("CARGO_BIN_EXE_sitl"))
        .args(["--instance", "18", "--map"])
        .arg(&path)
        .output()
        .expect("run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("boxes[0].max_m"), "{err}");
}
