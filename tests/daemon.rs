//! Hardware in the loop, through the built binary: `rollscan daemon` on the simulated rig (its
//! projector device on a pseudo-terminal, driven by the real serial driver; simulated cameras
//! exposing what it shows), scans triggered over the control socket and by the finger-present
//! event, faults injected live with `rollscan ctl inject`, and each scan folder checked against
//! the simulator's ground truth.

mod common;

use common::{TempDir, entries, rollscan, small, small_rig, stderr};
use serde_json::Value;
use std::io::Read;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

struct Daemon {
    child: Child,
    dir: TempDir,
    cfg: PathBuf,
    socket: PathBuf,
    spool: PathBuf,
    log: PathBuf,
}

/// The small rig with the test's own socket and spool; `daemon` and `extra` are more TOML
/// (`daemon` goes into the `[daemon]` table).
fn write_config(dir: &Path, daemon: &str, extra: &str) -> (PathBuf, PathBuf, PathBuf) {
    write_config_top(dir, "", daemon, extra)
}

/// [`write_config`] with top-level keys `top` first.
fn write_config_top(
    dir: &Path,
    top: &str,
    daemon: &str,
    extra: &str,
) -> (PathBuf, PathBuf, PathBuf) {
    let socket = dir.join("control.sock");
    let spool = dir.join("spool");
    let cfg = dir.join("scanner.toml");
    let text = format!(
        "{top}\n[daemon]\nsocket = {:?}\n{daemon}\n[output]\nspool_dir = {:?}\n[projector]\nreply_timeout_ms = 150\n{extra}\n{}",
        socket.to_str().unwrap(),
        spool.to_str().unwrap(),
        std::fs::read_to_string(small_rig()).unwrap()
    );
    std::fs::write(&cfg, text).unwrap();
    (cfg, socket, spool)
}

impl Daemon {
    fn start(tag: &str, daemon: &str, extra: &str) -> Daemon {
        Daemon::start_env(tag, daemon, extra, &[])
    }

    fn start_env(tag: &str, daemon: &str, extra: &str, env: &[(&str, &str)]) -> Daemon {
        Daemon::start_in(TempDir::new(tag), "", daemon, extra, env)
    }

    /// Starts in `dir` with top-level config keys `top`.
    fn start_in(
        dir: TempDir,
        top: &str,
        daemon: &str,
        extra: &str,
        env: &[(&str, &str)],
    ) -> Daemon {
        let (cfg, socket, spool) = write_config_top(dir.path(), top, daemon, extra);
        let log = dir.path().join("daemon.log");
        let child = Command::new(env!("CARGO_BIN_EXE_rollscan"))
            .args(["--config", cfg.to_str().unwrap(), "daemon"])
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap())
            .spawn()
            .unwrap();
        let mut d = Daemon {
            child,
            dir,
            cfg,
            socket,
            spool,
            log,
        };
        let t0 = Instant::now();
        while !d.socket.exists() {
            if let Some(st) = d.child.try_wait().unwrap() {
                panic!("the daemon exited ({st}) before it was ready:\n{}", d.log());
            }
            assert!(
                t0.elapsed() < Duration::from_secs(120),
                "not ready:\n{}",
                d.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        d
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// `rollscan ctl WORDS…`: (exit success, the JSON reply).
    fn ctl(&self, words: &[&str]) -> (bool, Value) {
        let o = Command::new(env!("CARGO_BIN_EXE_rollscan"))
            .args(["ctl", "--socket", self.socket.to_str().unwrap()])
            .args(words)
            .output()
            .unwrap();
        let v = serde_json::from_slice(&o.stdout).unwrap_or_else(|_| {
            panic!(
                "ctl {words:?}: no JSON reply: {}\n{}",
                String::from_utf8_lossy(&o.stderr),
                self.log()
            )
        });
        (o.status.success(), v)
    }

    /// One command straight over the socket (no process spawn: for bursts).
    fn raw(&self, cmd: &str) -> Value {
        use std::io::{BufRead, Write};
        let mut s = std::os::unix::net::UnixStream::connect(&self.socket).unwrap();
        s.write_all(format!("{cmd}\n").as_bytes()).unwrap();
        let mut line = String::new();
        std::io::BufReader::new(&s).read_line(&mut line).unwrap();
        serde_json::from_str(&line).unwrap()
    }

    fn scan(&self) -> Value {
        let (ok, v) = self.ctl(&["scan"]);
        assert_eq!(ok, v["ok"] == true, "{v}");
        v
    }

    fn scan_ok(&self) -> Value {
        let v = self.scan();
        assert!(v["ok"] == true, "the scan failed: {v}\n{}", self.log());
        v
    }

    fn status(&self) -> Value {
        self.ctl(&["status"]).1["status"].clone()
    }

    fn inject(&self, fault: &[&str]) {
        let mut w = vec!["inject"];
        w.extend_from_slice(fault);
        let (ok, v) = self.ctl(&w);
        assert!(ok, "{v}");
    }

    fn running(&mut self) -> bool {
        self.child.try_wait().unwrap().is_none()
    }

    /// SIGTERM; waits for the exit and returns (exit code, log).
    fn terminate(&mut self) -> (Option<i32>, String) {
        // SAFETY: kill(2) on our own child's pid.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                return (st.code(), self.log());
            }
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "no exit after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Every entry of the spool is a whole scan folder (no staging leftovers); returns them.
fn whole_scan_folders(spool: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in entries(spool) {
        assert!(e.starts_with("scan-"), "stray entry {e} in the spool");
        let p = spool.join(&e);
        for f in [
            "cloud.ply",
            "print.png",
            "mask.png",
            "stretch.png",
            "report.json",
        ] {
            assert!(p.join(f).is_file(), "{e} lacks {f}");
        }
        out.push(p);
    }
    out.sort();
    out
}

/// The scan folder's report against the simulator's ground truth: the decode and unwrap
/// targets of the earlier issues hold for scans taken through the daemon.
fn check_against_truth(folder: &Path) {
    let r: Value =
        serde_json::from_slice(&std::fs::read(folder.join("report.json")).unwrap()).unwrap();
    let d = &r["decode"]["all"];
    assert_eq!(d["fringe_order_errors"], 0, "{d}");
    assert!(d["decoded_fraction"].as_f64().unwrap() > 0.95, "{d}");
    assert!(d["proj_coord_rms_px"].as_f64().unwrap() < 0.2, "{d}");
    assert!(d["depth_rms_um"].as_f64().unwrap() < 30.0, "{d}");
    let u = &r["unwrap"];
    let dist = &u["distortion"];
    assert!(dist["all_pairs"].as_f64().unwrap() < 0.05, "{dist}");
    assert!(dist["local_pairs"].as_f64().unwrap() < 0.02, "{dist}");
    assert!(u["print_ncc"].as_f64().unwrap() > 0.9, "{u}");
    assert!(u["print_ncc_mirrored"].as_f64().unwrap().abs() < 0.2, "{u}");
}

fn wait_for(what: &str, d: &Daemon, f: impl Fn(&Value) -> bool) -> Value {
    let t0 = Instant::now();
    loop {
        let s = d.status();
        if f(&s) {
            return s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{what}: {s}\n{}",
            d.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn daemon_scans_on_command_and_on_finger_and_each_scan_matches_truth() {
    let mut d = Daemon::start("daemon", "", "");
    let mode = std::fs::metadata(&d.socket).unwrap().permissions().mode();
    assert_eq!(mode & 0o777, 0o660, "socket mode {mode:o}");
    assert_eq!(d.status()["state"], "idle");
    let a = d.scan_ok();
    // The finger a command names labels its scan only.
    let (ok, b) = d.ctl(&["scan", "--finger", "left-thumb"]);
    assert!(ok, "{b}");
    assert_eq!(
        (a["attempts"].as_u64(), b["attempts"].as_u64()),
        (Some(1), Some(1))
    );
    assert!(a["latency_ms"].as_f64().unwrap() >= a["capture_ms"].as_f64().unwrap());
    // The presence sensor's event, through the serial link, starts a scan by itself.
    d.inject(&["finger"]);
    let s = wait_for("the finger scan", &d, |s| s["scans_ok"] == 3);
    assert_eq!(s["scans_failed"], 0);
    let folders = whole_scan_folders(&d.spool);
    assert_eq!(folders.len(), 3);
    let fingers: Vec<String> = folders
        .iter()
        .map(|f| {
            let r: Value =
                serde_json::from_slice(&std::fs::read(f.join("report.json")).unwrap()).unwrap();
            r["finger_position"]["name"].as_str().unwrap().to_string()
        })
        .collect();
    let thumbs = fingers.iter().filter(|f| *f == "left-thumb").count();
    let unknown = fingers.iter().filter(|f| *f == "unknown").count();
    assert_eq!((thumbs, unknown), (1, 2), "{fingers:?}");
    for f in &folders {
        check_against_truth(f);
        let m = std::fs::metadata(f.join("print.png"))
            .unwrap()
            .permissions();
        assert_eq!(m.mode() & 0o777, 0o640);
    }
    // Successive scans are fresh captures (new sensor noise), not copies.
    let clouds: Vec<Vec<u8>> = folders
        .iter()
        .map(|f| std::fs::read(f.join("cloud.ply")).unwrap())
        .collect();
    assert!(clouds[0] != clouds[1] && clouds[1] != clouds[2]);
    let (code, log) = d.terminate();
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("blanked true, LED off"), "{log}");
}

#[test]
fn software_stepping_with_recording_matches_truth_and_replays_exactly() {
    let mut d = Daemon::start(
        "software",
        "record_frames = true",
        "[acquire]\nsync = \"software\"\n",
    );
    let v = d.scan_ok();
    let folder = PathBuf::from(v["folder"].as_str().unwrap());
    check_against_truth(&folder);
    assert!(folder.join("frames/frameset.toml").is_file());
    // The recording decodes to the same cloud, bit for bit.
    let replay = d.dir.path().join("replayed");
    let o = common::rollscan(&[
        "--config",
        d.cfg.to_str().unwrap(),
        "replay",
        folder.join("frames").to_str().unwrap(),
        "--out",
        replay.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let again = whole_scan_folders(&replay);
    assert_eq!(
        std::fs::read(again[0].join("cloud.ply")).unwrap(),
        std::fs::read(folder.join("cloud.ply")).unwrap()
    );
    let (code, _) = d.terminate();
    assert_eq!(code, Some(0));
}

/// A fault that fails the scan with `expect` in its error, with no scan folder left behind, the
/// daemon still running and the next scan succeeding once the fault is cleared.
fn fails_then_recovers(d: &mut Daemon, expect: &[&str]) -> Value {
    let before = whole_scan_folders(&d.spool).len();
    let failed = d.scan();
    let v = &failed;
    assert!(v["ok"] == false, "the scan should have failed: {v}");
    let e = v["error"].as_str().unwrap();
    for x in expect {
        assert!(e.contains(x), "{e:?} lacks {x:?}");
    }
    assert_eq!(
        whole_scan_folders(&d.spool).len(),
        before,
        "a folder was left"
    );
    assert!(d.running(), "the daemon died:\n{}", d.log());
    assert_eq!(d.status()["last_error"].as_str(), Some(e));
    let (ok, _) = d.ctl(&["clear"]);
    assert!(ok);
    let v = d.scan_ok();
    check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    failed
}

#[test]
fn garbage_on_the_serial_link_is_resynchronised() {
    let mut d = Daemon::start("garbage", "", "");
    d.inject(&["garbage", "6"]);
    let v = d.scan_ok();
    check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    let s = d.status();
    assert!(s["link_discarded_bytes"].as_u64().unwrap() > 0, "{s}");
    assert!(d.running());
}

#[test]
fn a_dropped_reply_is_retried_and_a_silent_projector_fails_naming_it() {
    let mut d = Daemon::start("reply", "", "");
    d.inject(&["drop-reply", "1"]);
    d.scan_ok();
    d.inject(&["silent"]);
    fails_then_recovers(&mut d, &["projector sim-projector", "no reply"]);
}

#[test]
fn a_late_pattern_switch_is_waited_for_and_a_too_late_one_fails() {
    let mut d = Daemon::start("late", "", "[acquire]\nsync = \"software\"\n");
    d.inject(&["late-switch", "30"]);
    let v = d.scan_ok();
    check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    d.inject(&["late-switch", "400"]);
    fails_then_recovers(
        &mut d,
        &["projector sim-projector", "not confirmed exposed"],
    );
}

#[test]
fn a_dropped_frame_is_retried_and_persistent_drops_fail_naming_the_camera() {
    let mut d = Daemon::start("drop", "", "");
    d.inject(&["drop-frame", "cam-left", "1"]);
    let v = d.scan_ok();
    assert_eq!(v["attempts"], 2, "{v}");
    check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    assert_eq!(d.status()["capture_retries"], 1);
    // A camera that loses every fifth frame fails every attempt.
    d.inject(&["lossy", "cam-left", "5"]);
    let v = fails_then_recovers(&mut d, &["camera cam-left", "dropped frame", "follows"]);
    assert_eq!(
        v["attempts"], 3,
        "every attempt (1 + acquire.retries) was made: {v}"
    );
}

#[test]
fn a_camera_that_times_out_fails_naming_it() {
    let mut d = Daemon::start("timeout", "", "");
    d.inject(&["camera-timeout", "cam-right"]);
    fails_then_recovers(&mut d, &["camera cam-right", "no frame within"]);
}

#[test]
fn a_camera_that_disappears_fails_naming_it_and_is_reopened() {
    let mut d = Daemon::start("gone", "", "");
    d.scan_ok();
    d.inject(&["camera-gone", "cam-centre"]);
    let v = d.scan();
    assert!(
        v["ok"] == false && v["error"].as_str().unwrap().contains("camera cam-centre"),
        "{v}"
    );
    // Still gone: reopening it fails, naming it.
    d.inject(&["camera-gone", "cam-centre"]);
    fails_then_recovers(
        &mut d,
        &["camera cam-centre", "cannot open", "No such device"],
    );
}

/// A finger that moves more than `decode.max_motion_px` allows is captured again
/// (`acquire.motion_retries`), and when every capture moved the scan fails naming the motion and
/// the captures taken; nothing is written and the daemon goes on.
#[test]
fn a_moving_finger_is_captured_again_then_fails_naming_the_motion() {
    let mut d = Daemon::start(
        "motion",
        "",
        "[acquire]\nmotion_retries = 2\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 10.0]\n",
    );
    let v = d.scan();
    assert!(v["ok"] == false, "a 10 mm/s drift was scanned: {v}");
    let e = v["error"].as_str().unwrap();
    for x in [
        "the finger moved during the capture",
        "decode.max_motion_px = 2",
        "3 capture(s), acquire.motion_retries = 2",
    ] {
        assert!(e.contains(x), "{e:?} lacks {x:?}");
    }
    assert!(whole_scan_folders(&d.spool).is_empty());
    let s = d.status();
    assert_eq!(s["motion_retries"].as_u64(), Some(2), "{s}");
    assert_eq!(s["scans_failed"].as_u64(), Some(1), "{s}");
    assert_eq!(d.log().matches("capturing again").count(), 2, "{}", d.log());
    assert!(d.running());
}

#[test]
fn a_projector_error_status_fails_naming_it() {
    let mut d = Daemon::start("status", "", "");
    d.inject(&["error", "Start"]);
    fails_then_recovers(
        &mut d,
        &["projector sim-projector", "Start failed with status"],
    );
}

#[test]
fn a_bad_config_names_the_key_and_the_daemon_does_not_start() {
    let t = TempDir::new("badcfg");
    for (extra, expect) in [
        ("[acquire]\nsyncc = \"software\"\n", "syncc"),
        ("[acquire]\nexposure_us = 20000\n", "acquire.exposure_us"),
        (
            "[sim.finger]\nhalf_width_mm = -1.0\n",
            "sim.finger.half_width_mm",
        ),
    ] {
        let (cfg, socket, spool) = write_config(t.path(), "", extra);
        let o = common::rollscan(&["--config", cfg.to_str().unwrap(), "daemon"]);
        let e = common::stderr(&o);
        assert!(!o.status.success(), "{e}");
        assert!(e.contains("scanner.toml") && e.contains(expect), "{e}");
        assert!(!socket.exists() && entries(&spool).is_empty());
    }
}

#[test]
fn sigterm_mid_scan_finishes_cleanly_blanks_and_exits_zero() {
    let mut d = Daemon::start("sigterm", "", "");
    let (ok, v) = d.ctl(&["trigger"]);
    assert!(ok, "{v}");
    wait_for("the capture to start", &d, |s| s["state"] != "idle");
    let spool = d.spool.clone();
    let socket = d.socket.clone();
    let (code, log) = d.terminate();
    assert_eq!(code, Some(0), "{log}");
    assert!(log.contains("blanked true, LED off"), "{log}");
    // The scan in flight was finished, whole.
    assert_eq!(whole_scan_folders(&spool).len(), 1, "{log}");
    assert!(!socket.exists(), "the socket was left behind");
}

#[test]
fn triggers_beyond_the_queue_are_refused_not_dropped() {
    let d = Daemon::start("queue", "queue = 1", "");
    let mut replies = Vec::new();
    for _ in 0..4 {
        replies.push(d.raw("trigger"));
    }
    let accepted = replies.iter().filter(|v| v["ok"] == true).count();
    let refused: Vec<&Value> = replies.iter().filter(|v| v["ok"] == false).collect();
    assert!(!refused.is_empty(), "{replies:?}");
    for r in &refused {
        assert!(r["error"].as_str().unwrap().contains("busy"), "{r}");
    }
    let s = wait_for("the accepted scans", &d, |s| {
        s["scans_ok"].as_u64().unwrap() as usize == accepted && s["state"] == "idle"
    });
    assert_eq!(
        s["triggers_refused"].as_u64().unwrap() as usize,
        refused.len()
    );
    assert_eq!(whole_scan_folders(&d.spool).len(), accepted);
}

#[test]
fn systemd_hears_ready_watchdog_and_stopping() {
    let t = TempDir::new("notify");
    let path = t.path().join("notify.sock");
    let rx = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
    rx.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    let mut d = Daemon::start_env(
        "notify",
        "",
        "",
        &[
            ("NOTIFY_SOCKET", path.to_str().unwrap()),
            ("WATCHDOG_USEC", "1000000"),
        ],
    );
    // Read on a thread all along: a Unix datagram socket queues only
    // net.unix.max_dgram_qlen (10) datagrams, and the daemon does not wait for a reader.
    let got = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let reader = {
        let got = got.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 512];
            rx.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
            while let Ok(n) = rx.recv(&mut buf) {
                let mut g = got.lock().unwrap();
                g.push_str(&String::from_utf8_lossy(&buf[..n]));
                g.push('\n');
                if g.contains("STOPPING=1") {
                    break;
                }
            }
        })
    };
    let t0 = Instant::now();
    loop {
        let g = got.lock().unwrap().clone();
        if g.contains("READY=1") && g.contains("WATCHDOG=1") {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no notification: {g}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    d.scan_ok();
    let (code, _) = d.terminate();
    assert_eq!(code, Some(0));
    reader.join().unwrap();
    let got = got.lock().unwrap().clone();
    assert!(got.contains("STATUS=capturing"), "{got}");
    assert!(got.contains("STOPPING=1"), "{got}");
}

/// The shipped unit file passes systemd's own checker (where systemd is installed).
#[test]
fn the_systemd_unit_verifies() {
    let unit = Path::new(env!("CARGO_MANIFEST_DIR")).join("systemd/rollscan.service");
    let text = std::fs::read_to_string(&unit).unwrap();
    for key in [
        "Type=notify",
        "WatchdogSec=",
        "Restart=on-failure",
        "NoNewPrivileges=yes",
        "ProtectSystem=strict",
        "PrivateTmp=yes",
        "ReadWritePaths=",
        "DeviceAllow=",
        "SupplementaryGroups=video dialout",
    ] {
        assert!(text.contains(key), "the unit lacks {key}");
    }
    let Ok(o) = Command::new("systemd-analyze")
        .args(["verify", "--man=no"])
        .arg(&unit)
        .output()
    else {
        eprintln!("systemd-analyze is not installed; only the unit's keys were checked");
        return;
    };
    let mut err = String::from_utf8_lossy(&o.stderr).into_owned();
    let _ = o.stdout.as_slice().read_to_string(&mut err);
    // The ExecStart binary need not be installed on the test machine.
    let real: Vec<&str> = err
        .lines()
        .filter(|l| !l.contains("/usr/bin/rollscan") && !l.trim().is_empty())
        .collect();
    assert!(real.is_empty(), "systemd-analyze verify: {err}");
    // Its exposure score (systemd 252+ can score a unit file offline): 1.3 before the
    // bounded-inputs work added the syscall deny list, RestrictRealtime, ProcSubset and the rest.
    let Ok(o) = Command::new("systemd-analyze")
        .args(["security", "--offline=true", "--no-pager"])
        .arg(&unit)
        .output()
    else {
        return;
    };
    let out = String::from_utf8_lossy(&o.stdout);
    if let Some(line) = out.lines().find(|l| l.contains("Overall exposure level")) {
        let score: f64 = line
            .split(':')
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("cannot read the score in {line:?}"));
        assert!(score <= 0.7, "systemd-analyze security: {line}\n{out}");
    } else {
        eprintln!("this systemd-analyze cannot score a unit offline: {out}");
    }
}

/// The shipped hardware config parses, and on a machine without the devices the daemon stops
/// at once with an error naming the missing device (here the projector's serial port, after a
/// calibration taken from a recorded frame set's manifest).
#[test]
fn the_hardware_config_fails_clearly_without_its_devices() {
    let t = TempDir::new("hwcfg");
    let set = t.path().join("set");
    let o = common::rollscan(&[
        "--config",
        small_rig().to_str().unwrap(),
        "simulate",
        "--out",
        set.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let shipped =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("config/scanner.toml"))
            .unwrap();
    let text = shipped
        .replace(
            "/etc/rollscan/calibration.toml",
            set.join("frameset.toml").to_str().unwrap(),
        )
        .replace(
            "/var/lib/rollscan/scans",
            t.path().join("spool").to_str().unwrap(),
        )
        .replace(
            "/run/rollscan/control.sock",
            t.path().join("c.sock").to_str().unwrap(),
        )
        .replace("/dev/ttyUSB0", "/dev/ttyUSB-rollscan-absent");
    let cfg = t.path().join("scanner.toml");
    std::fs::write(&cfg, text).unwrap();
    let o = common::rollscan(&["--config", cfg.to_str().unwrap(), "daemon"]);
    let e = common::stderr(&o);
    assert!(!o.status.success());
    assert!(
        e.contains("projector /dev/ttyUSB-rollscan-absent: cannot open"),
        "{e}"
    );
    // Without the calibration file, that is named instead.
    let o = common::rollscan(&[
        "--config",
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config/scanner.toml")
            .to_str()
            .unwrap(),
        "daemon",
        "--socket",
        t.path().join("d.sock").to_str().unwrap(),
    ]);
    let e = common::stderr(&o);
    assert!(
        !o.status.success() && e.contains("calibration /etc/rollscan/calibration.toml"),
        "{e}"
    );
}

/// `rollscan ctl reload`: a config with an unknown key or an impossible value is refused naming
/// the key, the daemon keeps the running config and the next scan succeeds; a good one applies
/// from the next scan; a change to the rig itself is refused until a restart.
#[test]
fn reload_refuses_a_bad_config_and_keeps_running() {
    let mut d = Daemon::start("reload", "", "");
    let good = std::fs::read_to_string(&d.cfg).unwrap();
    for (edit, expect) in [
        ("[unwrap]\nmethd = \"hull\"\n", "methd"),
        ("[acquire]\nexposure_us = 20000\n", "acquire.exposure_us"),
        ("[sim]\nseed = 7\n", "sim changed"),
        // Values that parse but would ask a stage for unbounded work (each aborted or wedged
        // the running daemon on its next scan before): refused by their ranges, key named.
        (
            "[unwrap]\nppi = 1e9\n",
            "unwrap.ppi: must be in [100, 2000]",
        ),
        ("[unwrap.knn]\nk = 0\n", "unwrap.knn.k"),
        ("[unwrap.base]\ncell_mm = 1e-6\n", "unwrap.base.cell_mm"),
        (
            "[unwrap.flatten]\nsmacof_sweeps = 1000000000\n",
            "unwrap.flatten.smacof_sweeps",
        ),
    ] {
        std::fs::write(&d.cfg, format!("{edit}{good}")).unwrap();
        let (ok, v) = d.ctl(&["reload"]);
        let e = v["error"].as_str().unwrap_or_default();
        assert!(
            !ok && e.contains("scanner.toml") && e.contains(expect),
            "{v}"
        );
        assert!(d.running());
        let v = d.scan_ok();
        check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    }
    // A good edit applies from the next scan.
    std::fs::write(&d.cfg, format!("[unwrap]\nmethod = \"hull\"\n{good}")).unwrap();
    let (ok, v) = d.ctl(&["reload"]);
    assert!(ok, "{v}");
    let v = d.scan_ok();
    let r: Value = serde_json::from_slice(
        &std::fs::read(Path::new(v["folder"].as_str().unwrap()).join("report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(r["unwrap"]["method"], "hull");
    assert_eq!(d.terminate().0, Some(0));
}

/// The control socket is bounded: a 100 MiB line is answered with an error after at most
/// 4 KiB was read (not echoed; the daemon's memory does not grow), a non-UTF-8 line gets a
/// reply, 1000 connections opened at once cost at most 16 threads and each gets a reply (served,
/// or "busy"), and afterwards other clients are served and a scan still matches the truth.
#[test]
fn the_control_socket_is_bounded() {
    use std::io::{BufRead, Read, Write};
    use std::os::unix::net::UnixStream;
    // 1000 client sockets need more descriptors than a default soft limit of 1024 leaves beside
    // the other tests' (raised toward the hard limit; fewer connections if that is low).
    let n_conns = {
        // SAFETY: plain getrlimit/setrlimit on this process's own descriptor limit.
        let mut lim: libc::rlimit = unsafe { std::mem::zeroed() };
        unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) };
        if lim.rlim_cur < 4096 {
            lim.rlim_cur = lim.rlim_max.min(4096);
            unsafe { libc::setrlimit(libc::RLIMIT_NOFILE, &lim) };
        }
        (lim.rlim_cur.saturating_sub(200) as usize).min(1000)
    };
    assert!(
        n_conns > 100,
        "descriptor limit too low for this test: {n_conns}"
    );
    let mut d = Daemon::start("socket-limits", "", "");
    let pid = d.child.id();
    let threads = || -> usize {
        let st = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
        st.lines()
            .find_map(|l| l.strip_prefix("Threads:"))
            .unwrap()
            .trim()
            .parse()
            .unwrap()
    };
    let reply_of = |s: &UnixStream| -> Value {
        let mut line = String::new();
        std::io::BufReader::new(s).read_line(&mut line).unwrap();
        serde_json::from_str(&line).unwrap_or_else(|_| panic!("not JSON: {line:?}"))
    };
    let rss0 = d.status()["rss_kib"].as_u64().unwrap();
    // 100 MiB without a newline, written while the daemon may already have answered.
    let s = UnixStream::connect(&d.socket).unwrap();
    let mut w = s.try_clone().unwrap();
    let writer = std::thread::spawn(move || {
        let chunk = vec![b'x'; 1 << 20];
        for _ in 0..100 {
            if w.write_all(&chunk).is_err() {
                break; // the daemon closed the connection: expected
            }
        }
    });
    let v = reply_of(&s);
    drop(s);
    writer.join().unwrap();
    let e = v["error"].as_str().unwrap();
    assert!(
        e.contains("longer than 4096 bytes") && !e.contains("xxx"),
        "{v}"
    );
    let rss1 = d.status()["rss_kib"].as_u64().unwrap();
    assert!(rss1 < rss0 + 20 * 1024, "RSS {rss0} → {rss1} KiB");
    // Not UTF-8.
    let mut s = UnixStream::connect(&d.socket).unwrap();
    s.write_all(b"sta\xfftus\n").unwrap();
    let v = reply_of(&s);
    assert!(v["error"].as_str().unwrap().contains("not UTF-8"), "{v}");
    // 1000 idle connections at once.
    let base = threads();
    let conns: Vec<UnixStream> = (0..n_conns)
        .map(|_| UnixStream::connect(&d.socket).unwrap())
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let peak = threads();
    assert!(peak <= base + 16, "threads {base} → {peak}");
    let (mut busy, mut timed_out) = (0, 0);
    for mut c in conns {
        c.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let mut buf = String::new();
        c.read_to_string(&mut buf).unwrap();
        let v: Value = serde_json::from_str(buf.trim()).unwrap_or_else(|_| panic!("{buf:?}"));
        let e = v["error"].as_str().unwrap_or_default();
        if e.contains("busy") {
            busy += 1;
        } else if e.contains("no command line") {
            timed_out += 1;
        }
    }
    eprintln!("threads {base} → {peak}; {busy} busy, {timed_out} timed out");
    assert_eq!(busy + timed_out, n_conns, "a reply each");
    assert!(d.ctl(&["status"]).0);
    let v = d.scan_ok();
    check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    assert_eq!(d.terminate().0, Some(0));
}

/// A stage that runs past `daemon.processing_budget_ms` fails that scan naming the stage, writes
/// nothing, and the daemon goes on (the next scan matches the truth); SIGTERM while a stage is
/// stalled for two minutes exits 0 well before the stall ends.
#[test]
fn a_stage_past_its_budget_fails_the_scan_and_sigterm_is_not_held_up() {
    // 5 s: a scan here takes ~1.3 s, more on a loaded machine, and must not be what fails.
    let mut d = Daemon::start("budget", "processing_budget_ms = 5000", "");
    d.inject(&["stall", "unwrap", "120000"]);
    let v = d.scan();
    let e = v["error"].as_str().unwrap_or_default();
    assert!(
        v["ok"] == false && e.contains("processing_budget_ms = 5000 ms in stage unwrap"),
        "{v}"
    );
    assert!(d.running());
    assert!(
        whole_scan_folders(&d.spool).is_empty(),
        "a folder for a failed scan"
    );
    d.inject(&["clear"]);
    let v = d.scan_ok();
    check_against_truth(Path::new(v["folder"].as_str().unwrap()));
    // The overdue scan's worker is still asleep: it must never write a folder.
    assert_eq!(whole_scan_folders(&d.spool).len(), 1);
    d.inject(&["stall", "render", "120000"]);
    let (ok, _) = d.ctl(&["trigger"]);
    assert!(ok);
    wait_for("processing", &d, |s| s["processing"] == true);
    let t0 = Instant::now();
    let (code, log) = d.terminate();
    let took = t0.elapsed();
    assert_eq!(code, Some(0), "{log}");
    // Bounded by the budget (5 s) plus the capture in flight, not by the 120 s stall.
    assert!(took < Duration::from_secs(30), "SIGTERM took {took:?}");
    assert!(log.contains("in stage render"), "{log}");
}

/// While a scan's processing is past its budget and still running (wedged), the daemon stops
/// pinging the watchdog, so systemd restarts it; once nothing is overdue the pings resume.
#[test]
fn the_watchdog_is_not_pinged_for_a_wedged_stage() {
    let t = TempDir::new("wedged");
    let path = t.path().join("notify.sock");
    let rx = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
    let mut d = Daemon::start_env(
        "wedged",
        // 3 s, not 1: the healthy scan at the end must fit in it on a loaded 2-core host
        // (1.4 s measured under a parallel test run).
        "processing_budget_ms = 3000",
        "",
        &[
            ("NOTIFY_SOCKET", path.to_str().unwrap()),
            ("WATCHDOG_USEC", "1000000"),
        ],
    );
    // WATCHDOG=1 datagrams within a window (pinged every 500 ms while healthy).
    let count_watchdog = |window: Duration| -> usize {
        rx.set_read_timeout(Some(Duration::from_millis(50)))
            .unwrap();
        let (t0, mut n) = (Instant::now(), 0);
        let mut b = [0u8; 512];
        while t0.elapsed() < window {
            if let Ok(k) = rx.recv(&mut b)
                && String::from_utf8_lossy(&b[..k]).contains("WATCHDOG=1")
            {
                n += 1;
            }
        }
        n
    };
    assert!(
        count_watchdog(Duration::from_millis(2500)) >= 2,
        "no pings at first"
    );
    // 12 s: the worker sleeps on after its scan has failed at 3 s.
    d.inject(&["stall", "unwrap", "12000"]);
    let v = d.scan();
    assert!(v["ok"] == false, "{v}");
    // What was sent before the failure (counted overdue before the reply) is in the buffer.
    rx.set_nonblocking(true).unwrap();
    while rx.recv(&mut [0u8; 512]).is_ok() {}
    rx.set_nonblocking(false).unwrap();
    let silent = count_watchdog(Duration::from_millis(2500));
    assert_eq!(silent, 0, "pinged {silent} times with a wedged stage");
    // The stall ends (12 s after it began); the worker returns and the pings come back.
    d.inject(&["clear"]);
    let t0 = Instant::now();
    let mut back = 0;
    while back == 0 && t0.elapsed() < Duration::from_secs(20) {
        back = count_watchdog(Duration::from_millis(500));
    }
    assert!(back > 0, "no pings after the worker returned:\n{}", d.log());
    d.scan_ok();
    let (code, log) = d.terminate();
    assert_eq!(code, Some(0), "{log}");
}

/// A staging folder left by a daemon killed with SIGKILL mid-write (a partial cloud.ply:
/// biometric data) is gone once the daemon starts again; committed scans stay.
#[test]
fn a_staged_folder_left_by_kill_9_is_removed_at_the_next_start() {
    let mut d = Daemon::start("stale-staging", "", "");
    let v = d.scan_ok();
    let kept = std::path::PathBuf::from(v["folder"].as_str().unwrap());
    // What `kill -9` during StagingDir's life leaves: a hidden folder named for a dead pid.
    let dead = {
        let mut c = Command::new("true").spawn().unwrap();
        let pid = c.id();
        c.wait().unwrap();
        pid
    };
    let stale = d.spool.join(format!(".scan-x.partial-{dead}"));
    std::fs::create_dir_all(&stale).unwrap();
    std::fs::write(stale.join("cloud.ply"), b"ply\nformat ascii 1.0\n").unwrap();
    let tmp = d.spool.join(format!(".report.json.tmp-{dead}"));
    std::fs::write(&tmp, b"{").unwrap();
    let (cfg, dir) = (d.cfg.clone(), d.dir.path().to_path_buf());
    d.child.kill().unwrap(); // SIGKILL
    d.child.wait().unwrap();
    assert!(stale.exists());
    let log = dir.join("daemon2.log");
    let mut child = Command::new(env!("CARGO_BIN_EXE_rollscan"))
        .args(["--config", cfg.to_str().unwrap(), "daemon"])
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while stale.exists() || tmp.exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "still there:\n{}",
            std::fs::read_to_string(&log).unwrap_or_default()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(
        kept.join("print.png").exists(),
        "a committed scan was removed"
    );
    // The daemon logs the removal just after it: wait for the line (a slow host may not have
    // written it yet when the files are gone) before stopping the daemon.
    let t0 = Instant::now();
    let mut l = String::new();
    while t0.elapsed() < Duration::from_secs(20) {
        l = std::fs::read_to_string(&log).unwrap_or_default();
        if l.contains("removed 2 staging") {
            break;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    assert!(l.contains("removed 2 staging"), "{l}");
}

/// While idle the daemon asks the projector for its status: a projector that falls silent shows
/// in `ctl status` (naming it) before any scan, and recovers there when it answers again.
#[test]
fn an_idle_projector_that_falls_silent_shows_in_status() {
    let d = Daemon::start("health", "health_interval_ms = 200", "");
    assert_eq!(d.status()["projector_ok"], true);
    d.inject(&["silent"]);
    let s = wait_for("the silence to be noticed", &d, |s| {
        s["projector_ok"] == false
    });
    let e = s["last_error"].as_str().unwrap();
    assert!(
        e.contains("projector sim-projector") && e.contains("no reply"),
        "{e}"
    );
    let (ok, _) = d.ctl(&["clear"]);
    assert!(ok);
    wait_for("the projector to answer again", &d, |s| {
        s["projector_ok"] == true
    });
    d.scan_ok();
}

/// Calibration end to end: the daemon runs the capture side (`ctl calibrate-capture lab`, 10
/// poses: the projector shows white and the schedule along u and v, the simulated cameras see
/// the printed target at the session's seeded poses), `rollscan calibrate` recovers the rig from
/// the session folder (its world frame aligned to the projector of the session's truth), and a
/// daemon then runs on the simulated rig decoding with that calibration: the scan's recorded
/// frame set carries it, and its print is as faithful as the same capture's decoded with the
/// true calibration (`rollscan scan`: capture 0, the same noise). A calibration naming other
/// devices is refused, naming the file.
#[test]
fn a_calibration_from_calibrate_runs_the_daemon_end_to_end() {
    let mut d = Daemon::start("calib-capture", "", "");
    let mut found = [0usize; 3];
    for k in 0..10 {
        let (ok, v) = d.ctl(&["calibrate-capture", "lab"]);
        assert!(
            ok && v["pose"] == format!("pose-{k:02}"),
            "{v}\n{}",
            d.log()
        );
        for (c, n) in v["cameras"]
            .as_array()
            .unwrap()
            .iter()
            .zip(found.iter_mut())
        {
            *n += (c["board_found"] == true) as usize;
        }
    }
    assert!(
        found.iter().all(|&n| n >= 7),
        "views with the board found: {found:?}"
    );
    // Scans still work after the target table (and it is back in the projector).
    d.scan_ok();
    let caps = d.spool.join("calibration/lab");
    let (code, log) = d.terminate();
    assert_eq!(code, Some(0), "{log}");
    let dir = TempDir::new("calibrated");
    let cal = dir.path().join("cal");
    let truth = caps.join("truth/calibration.toml");
    let o = rollscan(&[
        "--config",
        &small(),
        "calibrate",
        caps.to_str().unwrap(),
        "--out",
        cal.to_str().unwrap(),
        "--align",
        truth.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: Value =
        serde_json::from_slice(&std::fs::read(cal.join("report.json")).unwrap()).unwrap();
    for c in report["cameras"].as_array().unwrap() {
        assert!(c["rms_px"].as_f64().unwrap() <= 0.1, "{c}");
    }
    // The true calibration's print of capture 0.
    let base = dir.path().join("base");
    let o = rollscan(&[
        "--config",
        &small(),
        "scan",
        "--out",
        base.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let base_dir = PathBuf::from(String::from_utf8_lossy(&o.stdout).trim());
    let base_report: Value =
        serde_json::from_slice(&std::fs::read(base_dir.join("report.json")).unwrap()).unwrap();

    let top = format!(
        "calibration = {:?}",
        cal.join("calibration.toml").to_str().unwrap()
    );
    let mut d = Daemon::start_in(dir, &top, "record_frames = true", "", &[]);
    d.scan_ok();
    let folders = whole_scan_folders(&d.spool);
    assert_eq!(folders.len(), 1);
    let r: Value =
        serde_json::from_slice(&std::fs::read(folders[0].join("report.json")).unwrap()).unwrap();
    let (ncc, ncc0) = (
        r["unwrap"]["print_ncc"].as_f64().unwrap(),
        base_report["unwrap"]["print_ncc"].as_f64().unwrap(),
    );
    eprintln!(
        "print NCC {ncc:.4} (true calibration {ncc0:.4}); depth RMS {} µm (true calibration {} µm)",
        r["decode"]["all"]["depth_rms_um"], base_report["decode"]["all"]["depth_rms_um"]
    );
    assert_eq!(r["decode"]["all"]["fringe_order_errors"], 0, "{r}");
    assert!((ncc - ncc0).abs() <= 0.01 && ncc > 0.9, "{ncc} vs {ncc0}");
    // The recorded frame set carries the recovered calibration, number for number.
    let recorded = std::fs::read_to_string(folders[0].join("frames/frameset.toml")).unwrap();
    let recorded: toml::Value = toml::from_str(&recorded).unwrap();
    let ours: toml::Value =
        toml::from_str(&std::fs::read_to_string(cal.join("calibration.toml")).unwrap()).unwrap();
    assert_eq!(recorded["cameras"], ours["cameras"]);
    assert_eq!(recorded["projector"], ours["projector"]);
    let (code, log) = d.terminate();
    assert_eq!(code, Some(0), "{log}");

    // Devices that are not the rig's: refused at start, naming the file.
    let bad = d.dir.path().join("bad.toml");
    let text = std::fs::read_to_string(cal.join("calibration.toml"))
        .unwrap()
        .replace("cam-left", "cam-elsewhere");
    std::fs::write(&bad, text).unwrap();
    let o = rollscan(&[
        "--config",
        &{
            let c = d.dir.path().join("bad-config.toml");
            let body = std::fs::read_to_string(&d.cfg).unwrap().replace(
                cal.join("calibration.toml").to_str().unwrap(),
                bad.to_str().unwrap(),
            );
            std::fs::write(&c, body).unwrap();
            c.display().to_string()
        },
        "scan",
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("bad.toml") && e.contains("cam-elsewhere"),
        "{e}"
    );
}

/// Continuous triggering through the staged processing: every trigger becomes a scan, the
/// outcomes come in trigger order with none lost, and a stage that fails fails only its scan
/// (the injected one-shot failure in `merge` takes scan 1; scans 2–4 commit and match truth).
#[test]
fn continuous_triggers_commit_in_order_and_a_failing_stage_fails_only_its_scan() {
    let mut d = Daemon::start("stream", "queue = 4", "");
    d.inject(&["fail", "merge"]);
    for _ in 0..4 {
        let (ok, v) = d.ctl(&["trigger"]);
        assert!(ok, "{v}");
    }
    let s = wait_for("four outcomes", &d, |s| {
        s["scans_ok"].as_u64().unwrap_or(0) + s["scans_failed"].as_u64().unwrap_or(0) >= 4
    });
    assert_eq!(
        (s["scans_ok"].as_u64(), s["scans_failed"].as_u64()),
        (Some(3), Some(1)),
        "{s}"
    );
    let log = d.log();
    let outcomes: Vec<(u64, bool)> = log
        .lines()
        .filter_map(|l| {
            let rest = l.split("scan ").nth(1)?;
            let (n, tail) = rest.split_once(' ')?;
            let n: u64 = n.parse().ok()?;
            if tail.starts_with("ok:") {
                Some((n, true))
            } else if tail.starts_with("failed:") {
                assert!(tail.contains("stage merge: injected failure"), "{l}");
                Some((n, false))
            } else {
                None
            }
        })
        .collect();
    assert_eq!(
        outcomes,
        vec![(1, false), (2, true), (3, true), (4, true)],
        "outcomes in the log:\n{log}"
    );
    let folders = whole_scan_folders(&d.spool);
    assert_eq!(folders.len(), 3, "{folders:?}");
    check_against_truth(&folders[2]);
    let (code, log) = d.terminate();
    assert_eq!(code, Some(0), "{log}");
}
