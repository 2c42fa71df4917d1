//! Faults a drone survives: a signal mid-run (no output, no temporary), a temporary a killed
//! run left (cleaned by the next), outputs that are devices, links or folders, and an image
//! header that claims a huge size (refused before any large allocation).

use crate::common::*;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

fn spawn(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_dv"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn dv")
}

/// Sends `signal` (a `kill` name) to `child` once it has run for `after` past installing its
/// handler (its signal watcher thread is up: two threads in `/proc`).
fn signal(child: &Child, signal: &str, after: Duration) {
    let tasks = format!("/proc/{}/task", child.id());
    let t0 = Instant::now();
    while std::fs::read_dir(&tasks).map_or(0, |d| d.count()) < 2 && t0.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(after);
    let ok = Command::new("sh")
        .args(["-c", &format!("kill -{signal} {}", child.id())])
        .status()
        .expect("sh");
    assert!(ok.success(), "kill -{signal}");
}

/// The `.dv-*` temporaries in `dir`.
fn temporaries(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".dv-"))
        .collect()
}

/// A slow single frame: the paper's five-step schedule on a real 640×480 pair.
fn slow_infer(out: &Path) -> Child {
    let (l, r) = oakd("living_room");
    spawn(&[
        "infer",
        s(&l),
        s(&r),
        "-o",
        s(out),
        "--preset",
        "acvnet-sceneflow",
        "--uncertainty",
        s(&out.with_extension("u.pfm")),
    ])
}

#[test]
fn sigint_and_sigterm_leave_no_output_and_no_temporary() {
    for sig in ["INT", "TERM"] {
        let t = tempfile::tempdir().unwrap();
        let out = t.path().join("d.pfm");
        let child = slow_infer(&out);
        signal(&child, sig, Duration::from_millis(400));
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(130), "SIG{sig}: {err}");
        assert!(err.contains("interrupted"), "SIG{sig}: {err}");
        assert!(
            !out.exists() && !out.with_extension("u.pfm").exists(),
            "SIG{sig} left an output"
        );
        assert!(
            temporaries(t.path()).is_empty(),
            "SIG{sig} left {:?}",
            temporaries(t.path())
        );
    }
}

#[test]
fn a_sequence_stopped_by_sigterm_keeps_whole_frames_only() {
    let t = tempfile::tempdir().unwrap();
    let (ld, rd, out) = (t.path().join("l"), t.path().join("r"), t.path().join("out"));
    std::fs::create_dir_all(&ld).unwrap();
    std::fs::create_dir_all(&rd).unwrap();
    for (i, name) in ["corridor", "cycles", "living_room", "selfie"].iter().enumerate() {
        let (l, r) = oakd(name);
        std::fs::copy(l, ld.join(format!("{i}.png"))).unwrap();
        std::fs::copy(r, rd.join(format!("{i}.png"))).unwrap();
    }
    let child = spawn(&["infer", s(&ld), s(&rd), "-o", s(&out), "--color", s(&out)]);
    signal(&child, "TERM", Duration::from_millis(1500));
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(temporaries(&out).is_empty(), "{:?}", temporaries(&out));
    // Every frame written is whole: its disparity and its picture, and the disparity reads back.
    for e in std::fs::read_dir(&out).unwrap().filter_map(|e| e.ok()) {
        let p = e.path();
        if p.extension().is_some_and(|x| x == "pfm") {
            let (w, h, d) = read_pfm(&p);
            assert_eq!((w, h, d.len()), (640, 480, 640 * 480));
            assert!(p.with_extension("png").is_file(), "{} without its picture", p.display());
        }
    }
}

#[test]
fn sigkill_leaves_nothing_at_the_output_and_the_next_run_cleans_up() {
    let t = tempfile::tempdir().unwrap();
    let out = t.path().join("d.pfm");
    let mut child = slow_infer(&out);
    signal(&child, "KILL", Duration::from_millis(400));
    child.wait().unwrap();
    assert!(!out.exists(), "SIGKILL: an output at the path");
    // What a run killed while writing leaves: a temporary named after its (dead) process.
    let mut dead = Command::new("true").spawn().unwrap();
    dead.wait().unwrap();
    let stale = t.path().join(format!(".dv-{}-abc123", dead.id()));
    std::fs::write(&stale, b"half a file").unwrap();
    // One of a process that still runs (this test) is not touched.
    let live = t.path().join(format!(".dv-{}-xyz789", std::process::id()));
    std::fs::write(&live, b"in use").unwrap();
    let (l, r, _) = frame(0);
    ok(&["infer", s(&l), s(&r), "-o", s(&out)]);
    assert!(out.is_file());
    assert!(!stale.exists(), "the stale temporary is cleaned up");
    assert!(live.exists(), "a live process's temporary is left alone");
}

#[test]
fn outputs_that_are_devices_links_or_folders_are_refused_untouched() {
    let t = tempfile::tempdir().unwrap();
    let (l, r, _) = frame(0);
    let full = Path::new("/dev/full");
    assert!(full.exists(), "/dev/full is needed for this test");
    let o = dv(&["infer", s(&l), s(&r), "-o", "/dev/full"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a regular file"));
    assert!(!full.is_file() && full.exists(), "/dev/full is still the device");
    // A dangling link: refused, and nothing created where it points.
    let target = t.path().join("nowhere.pfm");
    let link = t.path().join("link.pfm");
    std::os::unix::fs::symlink(&target, &link).unwrap();
    bad(
        &["infer", s(&l), s(&r), "-o", s(&link)],
        &target,
        "dangling symbolic link",
    );
    assert!(std::fs::symlink_metadata(&link).unwrap().file_type().is_symlink());
    // A link to a file is written through: the file changes, the link stays a link.
    let real = t.path().join("real.pfm");
    std::fs::write(&real, b"old").unwrap();
    let good = t.path().join("good.pfm");
    std::os::unix::fs::symlink(&real, &good).unwrap();
    ok(&["infer", s(&l), s(&r), "-o", s(&good)]);
    assert!(std::fs::symlink_metadata(&good).unwrap().file_type().is_symlink());
    assert_eq!(read_pfm(&real).0, 160);
    // A folder, and a file under a missing folder.
    bad(
        &["infer", s(&l), s(&r), "-o", s(t.path())],
        &t.path().join("never"),
        "is a directory",
    );
    let missing = t.path().join("no/such/d.pfm");
    bad(&["infer", s(&l), s(&r), "-o", s(&missing)], &missing, "does not exist");
}

/// A PNG whose header claims `w × h` RGB pixels, with a valid IHDR checksum and no data.
fn png_header(w: u32, h: u32) -> Vec<u8> {
    fn crc(bytes: &[u8]) -> u32 {
        let mut c = 0xffff_ffffu32;
        for &b in bytes {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 { 0xedb8_8320 ^ (c >> 1) } else { c >> 1 };
            }
        }
        !c
    }
    let mut chunk = b"IHDR".to_vec();
    chunk.extend(w.to_be_bytes());
    chunk.extend(h.to_be_bytes());
    chunk.extend([8, 2, 0, 0, 0]);
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    png.extend(13u32.to_be_bytes());
    png.extend(&chunk);
    png.extend(crc(&chunk).to_be_bytes());
    png
}

#[test]
fn an_absurd_declared_image_size_is_refused_before_allocating() {
    let t = tempfile::tempdir().unwrap();
    let huge = t.path().join("huge.png");
    std::fs::write(&huge, png_header(200_000, 200_000)).unwrap();
    let out = t.path().join("d.pfm");
    let started = Instant::now();
    // GNU time reports the child's peak resident set (kB) on its last stderr line.
    let o = Command::new("/usr/bin/time")
        .args(["-f", "%M"])
        .arg(env!("CARGO_BIN_EXE_dv"))
        .args(["infer", s(&huge), s(&huge), "-o", s(&out)])
        .output()
        .expect("/usr/bin/time is needed for this test (Debian package `time`)");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("huge.png"), "{err}");
    let peak_kb: f64 = err
        .lines()
        .last()
        .and_then(|l| l.trim().parse().ok())
        .expect("peak RSS");
    assert!(peak_kb < 64.0 * 1024.0, "peak RSS {peak_kb} kB for a refused header");
    assert!(started.elapsed() < Duration::from_secs(20));
    assert!(!out.exists());
}
