//! `rollscan daemon`: the scanner service.
//!
//! A capture thread, a chain of processing stages on their own threads, and bounded channels
//! between them all (the threads live here and in [`crate::pipeline`]):
//!
//! ```text
//!  control socket ─┐                  capture thread
//!  finger present ─┴─► scan queue ─► (projector + cameras) ─(1)─► dispatcher ─(0)─► decode
//!                     (daemon.queue)  acquire with retries                            │ (0)
//!       reply, log ◄── collector ◄─(0)── write ◄─(0)── render ◄─(0)── unwrap ◄─(0)── merge
//!                     (trigger order, budget)
//! ```
//!
//! (n): channel capacity; 0 is a rendezvous, the scan passes when the next stage takes it.
//! Each stage ([`crate::app::ScanStage`]) holds one scan at a time, so on a host with more cores
//! consecutive scans overlap stage by stage (scan N+1 decodes while scan N unwraps); a full
//! channel blocks the stage before it, up to the capture thread, and a trigger beyond
//! `daemon.queue` waiting scans is refused with a reply saying so, never dropped. A stage's
//! error travels on as data: that scan fails, is reported to its requester and logged, and the
//! next one proceeds. The collector reports outcomes in trigger order and enforces
//! `daemon.processing_budget_ms`: a scan stuck in a stage fails naming it, and that stage's
//! worker is abandoned to finish alone (it may never write) while a fresh one serves the scans
//! behind it. SIGINT/SIGTERM: stop taking triggers, finish the capture and processing in
//! flight, fail what is still queued, blank the projector and switch its LED off, close the
//! cameras, remove the socket, exit 0. Under systemd: READY, STATUS, WATCHDOG (while the capture
//! thread is alive and no stage is wedged past its budget) and STOPPING notifications.

use crate::acquire::Capture;
use crate::app::{Processor, ScanStage, SimScanner};
use crate::config::{Config, RigKind};
use crate::ctl::{Command, Fault};
use crate::hw::projector::Event;
use crate::hw::protocol::Op;
use crate::hw::rig::Rig;
use crate::hw::sim::SimRig;
use crate::hw::sim::projector::{Faults, SimShared};
use crate::notify::Notifier;
use crate::pipeline::Prepared;
use anyhow::{Context, Result, bail};
use crossbeam_channel::{Receiver, Sender, TryRecvError, TrySendError, bounded};
use serde::Serialize;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::fs::PermissionsExt;
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// What started a scan.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Trigger {
    /// `rollscan ctl scan`.
    Control,
    /// The projector's finger-present event.
    Finger,
}

struct ScanRequest {
    number: u64,
    trigger: Trigger,
    queued: Instant,
    reply: Option<Sender<Outcome>>,
    /// Captures already refused for motion (`acquire.motion_retries`).
    moved: u32,
    /// The finger it holds, when the command said (else `output.finger`).
    finger: Option<crate::formats::finger::FingerPosition>,
}

/// The result of one scan, as `rollscan ctl scan` prints it.
#[derive(Clone, Debug, Serialize)]
pub struct Outcome {
    pub ok: bool,
    pub scan: u64,
    pub trigger: Trigger,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub folder: Option<PathBuf>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Capture attempts (1 when nothing was retried).
    pub attempts: u32,
    pub capture_ms: f64,
    /// From the trigger to the scan folder (print.png included) being committed.
    pub latency_ms: f64,
}

/// `rollscan ctl status`.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Status {
    /// "idle", "capturing" or "processing" (capturing wins when both run).
    pub state: &'static str,
    pub capturing: bool,
    pub processing: bool,
    pub rig: &'static str,
    pub projector: String,
    /// Whether the projector answered its last status query (asked every
    /// `daemon.health_interval_ms` while idle).
    pub projector_ok: bool,
    pub cameras: Vec<String>,
    pub uptime_s: f64,
    pub queued: usize,
    pub scans_ok: u64,
    pub scans_failed: u64,
    /// Capture attempts retried (lost or stale frames, timeouts).
    pub capture_retries: u64,
    /// Scans captured again because the finger moved (`acquire.motion_retries`).
    pub motion_retries: u64,
    /// Triggers refused because the queue was full.
    pub triggers_refused: u64,
    pub last_scan: Option<PathBuf>,
    pub last_error: Option<String>,
    /// Serial link diagnostics: bytes discarded while resynchronising, corrupt frames.
    pub link_discarded_bytes: usize,
    pub link_bad_frames: usize,
    /// Resident memory of the daemon, KiB.
    pub rss_kib: u64,
    /// Live heap bytes of the daemon, KiB (counted by the binary's allocator): what RSS holds
    /// beyond it is memory the allocator keeps for reuse.
    pub heap_kib: u64,
}

struct Shared {
    status: Mutex<Status>,
    shutdown: AtomicBool,
    started: Instant,
    next_number: AtomicU64,
    /// The capture thread's last sign of life, ms since `started` (for the watchdog).
    heartbeat_ms: AtomicU64,
    /// Scans whose processing outlived its budget and still runs (the watchdog waits for 0).
    overdue: AtomicU64,
    /// Scans in the processing stages (dispatched, outcome not yet reported).
    in_flight: std::sync::atomic::AtomicUsize,
    /// The simulated devices, for fault injection.
    sim: Mutex<Option<(Arc<SimShared>, Arc<SimRig>)>>,
    notifier: Notifier,
    queue: usize,
    /// The running config (replaced by `rollscan ctl reload`) and the file it came from.
    config: Mutex<Arc<Config>>,
    config_path: Option<PathBuf>,
    /// Target captures for the capture thread (`ctl calibrate-capture`), one at a time.
    target_tx: Sender<TargetJob>,
}

/// One `ctl calibrate-capture SESSION`: the session's name and where to reply.
struct TargetJob {
    session: String,
    reply: Sender<serde_json::Value>,
}

impl Shared {
    fn status(&self) -> MutexGuard<'_, Status> {
        self.status.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn config(&self) -> Arc<Config> {
        self.config
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    fn beat(&self) {
        self.heartbeat_ms
            .store(self.started.elapsed().as_millis() as u64, Ordering::Relaxed);
    }

    /// Updates the status and tells systemd.
    fn set(&self, f: impl FnOnce(&mut Status)) {
        let line = {
            let mut s = self.status();
            f(&mut s);
            s.state = if s.capturing {
                "capturing"
            } else if s.processing {
                "processing"
            } else {
                "idle"
            };
            format!(
                "STATUS={}; {} ok, {} failed, {} queued",
                s.state, s.scans_ok, s.scans_failed, s.queued
            )
        };
        self.notifier.notify(&line);
    }

    /// Queues a scan; Err says why not (queue full, stopping).
    fn enqueue(
        &self,
        tx: &Sender<ScanRequest>,
        trigger: Trigger,
        reply: Option<Sender<Outcome>>,
        finger: Option<crate::formats::finger::FingerPosition>,
    ) -> Result<u64, String> {
        if self.shutdown.load(Ordering::SeqCst) {
            return Err("the daemon is stopping".into());
        }
        let number = self.next_number.fetch_add(1, Ordering::SeqCst);
        let req = ScanRequest {
            number,
            trigger,
            queued: Instant::now(),
            reply,
            moved: 0,
            finger,
        };
        match tx.try_send(req) {
            Ok(()) => {
                self.set(|s| s.queued += 1);
                Ok(number)
            }
            Err(TrySendError::Full(_)) => {
                self.set(|s| s.triggers_refused += 1);
                Err(format!(
                    "busy: {} scans already waiting (daemon.queue = {}); trigger refused",
                    self.queue, self.queue
                ))
            }
            Err(TrySendError::Disconnected(_)) => Err("the daemon is stopping".into()),
        }
    }
}

fn rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1)?.parse::<u64>().ok())
        .map_or(0, |pages| pages * 4)
}

/// Runs the daemon until SIGINT/SIGTERM. `socket` overrides `daemon.socket`.
pub fn run(cfg: Config, config_path: Option<PathBuf>, socket: Option<PathBuf>) -> Result<()> {
    let cfg = Arc::new(cfg);
    let socket = socket.unwrap_or_else(|| cfg.file.daemon.socket.clone());
    let spool = &cfg.file.output.spool_dir;
    crate::output::create_private_dir(spool)
        .with_context(|| format!("output.spool_dir {}: cannot create", spool.display()))?;
    // What a killed daemon was staging (partial biometric data) goes at start.
    match crate::output::remove_stale_staging(spool) {
        Ok(0) => {}
        Ok(n) => tracing::warn!(
            "output.spool_dir {}: removed {n} staging folder(s) a killed rollscan left",
            spool.display()
        ),
        Err(e) => bail!(
            "output.spool_dir {}: cannot clean stale staging: {e}",
            spool.display()
        ),
    }
    let notifier = Notifier::from_env();
    let (processor, sim_rig) = match cfg.file.rig {
        RigKind::Sim => {
            let scanner = Arc::new(SimScanner::new(&cfg, None)?);
            let rig = scanner.rig.clone();
            if cfg.file.sim.prerendered_captures > 0 {
                let t0 = Instant::now();
                let n = rig.prerender();
                tracing::info!(
                    "pre-rendered {n} frames of sim.prerendered_captures = {} in {:.1} s",
                    cfg.file.sim.prerendered_captures,
                    t0.elapsed().as_secs_f64()
                );
            }
            (Processor::Sim(scanner), Some(rig))
        }
        RigKind::Hardware => (
            Processor::Hardware(Box::new(Prepared::new(
                &crate::hw::rig::read_calibration(&cfg.file.calibration)?,
                cfg.file.patterns.orientation,
            ))),
            None,
        ),
    };
    let rig = Rig::open(&cfg, sim_rig.clone())?;
    tracing::info!("projector {}: {}", rig.link.device(), rig.info);
    let listener = bind_socket(&socket)?;
    let (target_tx, target_rx) = bounded::<TargetJob>(1);
    let shared = Arc::new(Shared {
        target_tx,
        status: Mutex::new(Status {
            state: "idle",
            rig: match cfg.file.rig {
                RigKind::Sim => "sim",
                RigKind::Hardware => "hardware",
            },
            projector: format!("{}: {}", rig.link.device(), rig.info),
            cameras: rig.cameras.iter().map(|c| c.id()).collect(),
            projector_ok: true,
            ..Status::default()
        }),
        shutdown: AtomicBool::new(false),
        started: Instant::now(),
        next_number: AtomicU64::new(1),
        heartbeat_ms: AtomicU64::new(0),
        overdue: AtomicU64::new(0),
        in_flight: std::sync::atomic::AtomicUsize::new(0),
        sim: Mutex::new(rig.sim.as_ref().map(|s| (s.shared(), s.rig.clone()))),
        notifier,
        queue: cfg.file.daemon.queue,
        config: Mutex::new(cfg.clone()),
        config_path,
    });
    {
        let sh = shared.clone();
        ctrlc::set_handler(move || {
            if !sh.shutdown.swap(true, Ordering::SeqCst) {
                tracing::info!("stop requested: finishing the scan in flight");
            }
        })
        .context("installing the SIGINT/SIGTERM handler")?;
    }
    let (req_tx, req_rx) = bounded::<ScanRequest>(cfg.file.daemon.queue);
    let (proc_tx, proc_rx) = bounded::<(ScanRequest, Capture, Arc<Config>)>(1);

    let capture = {
        let (sh, tx) = (shared.clone(), req_tx.clone());
        std::thread::Builder::new()
            .name("capture".into())
            .spawn(move || capture_loop(rig, sim_rig, &sh, &req_rx, &target_rx, &tx, proc_tx))?
    };
    let processing = {
        let (sh, retry_tx) = (shared.clone(), req_tx.clone());
        std::thread::Builder::new()
            .name("processing".into())
            .spawn(move || process_loop(processor, &sh, proc_rx, &retry_tx))?
    };
    let control = {
        let sh = shared.clone();
        std::thread::Builder::new()
            .name("control".into())
            .spawn(move || control_loop(listener, &sh, &req_tx))?
    };
    tracing::info!("ready: control socket {}", socket.display());
    shared.notifier.notify("READY=1\nSTATUS=idle");

    let watchdog = Notifier::watchdog_interval();
    let tick = watchdog.map_or(Duration::from_millis(100), |w| {
        (w / 4).min(Duration::from_millis(100))
    });
    let mut last_ping = Instant::now();
    while !shared.shutdown.load(Ordering::SeqCst) {
        std::thread::sleep(tick);
        if (capture.is_finished() || processing.is_finished())
            && !shared.shutdown.load(Ordering::SeqCst)
        {
            shared.shutdown.store(true, Ordering::SeqCst);
            let _ = std::fs::remove_file(&socket);
            bail!("a daemon thread stopped unexpectedly");
        }
        if let Some(w) = watchdog
            && last_ping.elapsed() >= w / 2
        {
            // Ping only while the capture thread is alive (not stuck in a device call) and no
            // scan's processing has outlived its budget (a wedged stage gets us restarted).
            let age = (shared.started.elapsed().as_millis() as u64)
                .saturating_sub(shared.heartbeat_ms.load(Ordering::Relaxed));
            if Duration::from_millis(age) < w && shared.overdue.load(Ordering::SeqCst) == 0 {
                shared.notifier.notify("WATCHDOG=1");
                last_ping = Instant::now();
            }
        }
    }
    shared.notifier.notify("STOPPING=1\nSTATUS=stopping");
    let r = capture.join();
    let p = processing.join();
    let _ = control.join();
    let _ = std::fs::remove_file(&socket);
    if r.is_err() || p.is_err() {
        bail!("a daemon thread panicked");
    }
    let s = shared.status().clone();
    tracing::info!(
        "stopped: {} scans ok, {} failed",
        s.scans_ok,
        s.scans_failed
    );
    Ok(())
}

/// Binds the control socket (mode 0660), refusing to steal one a live daemon listens on.
fn bind_socket(path: &Path) -> Result<UnixListener> {
    if let Some(dir) = path.parent()
        && !dir.as_os_str().is_empty()
        && !dir.exists()
    {
        crate::output::create_private_dir(dir).with_context(|| {
            format!("daemon.socket {}: cannot create its folder", path.display())
        })?;
    }
    if path.exists() {
        if UnixStream::connect(path).is_ok() {
            bail!(
                "daemon.socket {}: another rollscan daemon is listening there",
                path.display()
            );
        }
        std::fs::remove_file(path).with_context(|| {
            format!(
                "daemon.socket {}: cannot remove the stale socket",
                path.display()
            )
        })?;
    }
    let l = UnixListener::bind(path)
        .with_context(|| format!("daemon.socket {}: cannot bind", path.display()))?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o660))
        .with_context(|| format!("daemon.socket {}: cannot set mode 0660", path.display()))?;
    l.set_nonblocking(true)?;
    Ok(l)
}

fn fail(sh: &Shared, req: ScanRequest, error: String, attempts: u32) {
    tracing::error!("scan {} failed: {error}", req.number);
    let outcome = Outcome {
        ok: false,
        scan: req.number,
        trigger: req.trigger,
        folder: None,
        error: Some(error.clone()),
        attempts,
        capture_ms: 0.0,
        latency_ms: req.queued.elapsed().as_secs_f64() * 1e3,
    };
    sh.set(|s| {
        s.scans_failed += 1;
        s.last_error = Some(error);
    });
    if let Some(r) = req.reply {
        let _ = r.send(outcome);
    }
}

fn capture_loop(
    mut rig: Rig,
    sim_rig: Option<Arc<SimRig>>,
    sh: &Shared,
    req_rx: &Receiver<ScanRequest>,
    target_rx: &Receiver<TargetJob>,
    req_tx: &Sender<ScanRequest>,
    proc_tx: Sender<(ScanRequest, Capture, Arc<Config>)>,
) {
    let mut last_finger: Option<Instant> = None;
    let mut link_warned = false;
    let mut last_check = Instant::now();
    // The acquisition settings loaded into the projector.
    let mut configured = sh.config().file.acquire;
    while !sh.shutdown.load(Ordering::SeqCst) {
        sh.beat();
        let cfg = sh.config();
        let holdoff = Duration::from_millis(cfg.file.daemon.finger_holdoff_ms);
        match req_rx.try_recv() {
            Ok(req) => {
                if cfg.file.acquire != configured && !rig.link_broken {
                    let schedule = rig
                        .sim
                        .as_ref()
                        .map_or(cfg.file.patterns.clone(), |s| s.rig.schedule.clone());
                    match crate::acquire::configure(&mut rig.link, &schedule, &cfg.file.acquire) {
                        Ok(()) => configured = cfg.file.acquire,
                        Err(e) => {
                            sh.set(|s| s.queued = s.queued.saturating_sub(1));
                            fail(sh, req, format!("applying the reloaded [acquire]: {e}"), 0);
                            continue;
                        }
                    }
                }
                capture_one(&cfg, &mut rig, &sim_rig, sh, req, &proc_tx);
                continue;
            }
            Err(TryRecvError::Disconnected) => break,
            Err(TryRecvError::Empty) => {}
        }
        if let Ok(job) = target_rx.try_recv() {
            let v = match capture_target(&cfg, &mut rig, sh, &job.session) {
                Ok(v) => v,
                Err(e) => {
                    tracing::error!("calibrate-capture {}: {e:#}", job.session);
                    err_json(format!("{e:#}"))
                }
            };
            let _ = job.reply.send(v);
            // The scan table goes back in before anything else uses the projector.
            configured = sh.config().file.acquire;
            continue;
        }
        // Idle: ask the projector how it is now and then, so a silent or vanished device shows
        // in `ctl status` (and in the log) before a scan needs it.
        let interval = Duration::from_millis(cfg.file.daemon.health_interval_ms);
        if !interval.is_zero() && last_check.elapsed() >= interval {
            check_projector(&mut rig, sh);
            last_check = Instant::now();
            continue;
        }
        // Idle: listen for the presence sensor.
        match rig.link.next_event(Duration::from_millis(5)) {
            Ok(Some(Event::FingerPresent(true))) => {
                let held = last_finger.is_some_and(|t| t.elapsed() < holdoff);
                if cfg.file.daemon.finger_trigger && !held {
                    last_finger = Some(Instant::now());
                    match sh.enqueue(req_tx, Trigger::Finger, None, None) {
                        Ok(n) => tracing::info!("finger present: scan {n} queued"),
                        Err(e) => tracing::warn!("finger present: {e}"),
                    }
                }
            }
            Ok(_) => link_warned = false,
            Err(e) => {
                if !link_warned {
                    tracing::warn!("{e}");
                    link_warned = true;
                }
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
    // Stopping: what is queued and not started fails with a reply; the capture in flight (if
    // any) has finished above and its processing finishes on the other thread.
    while let Ok(req) = req_rx.try_recv() {
        sh.set(|s| s.queued = s.queued.saturating_sub(1));
        fail(sh, req, "the daemon is stopping".into(), 0);
    }
    drop(proc_tx);
    let Rig {
        link, cameras, sim, ..
    } = rig;
    drop(link); // blanks the projector and switches its LED off
    drop(cameras);
    if let Some(s) = sim {
        let st = s.device.state();
        tracing::info!(
            "simulated projector at exit: blanked {}, LED {}, sequence {}",
            st.blanked,
            if st.led_on { "on" } else { "off" },
            if st.running { "running" } else { "stopped" }
        );
    }
}

/// One target capture (`ctl calibrate-capture SESSION`) on the capture thread: the projector
/// shows white and the schedule along u and v, every camera's frames become the session's next
/// pose, and the projector gets the scan table back whatever happened. On the simulated rig the
/// cameras see the `[calibrate] target` at the session's next seeded pose (the poses of
/// `rollscan simulate --target` with the same seed). The reply says, per camera, whether the
/// board was found in the white frame, so the operator can move it and try again.
fn capture_target(
    cfg: &Config,
    rig: &mut Rig,
    sh: &Shared,
    session: &str,
) -> Result<serde_json::Value> {
    use crate::calibration::{add_pose, session_manifest};
    if rig.link_broken || rig.broken {
        bail!("the rig is recovering from a failure; run a scan first, then capture again");
    }
    let dir = cfg.file.output.spool_dir.join("calibration").join(session);
    let schedule = rig
        .sim
        .as_ref()
        .map_or(cfg.file.patterns.clone(), |s| s.rig.schedule.clone());
    let board = cfg.file.calibrate.target;
    let source = if rig.sim.is_some() {
        "simulated"
    } else {
        "hardware"
    };
    let m = session_manifest(&dir, source, board, &schedule, &rig.calibration)?;
    let mut index = m.poses.len();
    while dir.join(format!("pose-{index:02}")).exists() {
        index += 1; // an unlisted pose folder a crash left
    }
    let name = format!("pose-{index:02}");
    let table = crate::acquire::calibration_table(&schedule);
    sh.set(|s| s.capturing = true);
    tracing::info!("calibrate-capture {session}: {name}");
    let loaded = crate::acquire::configure_table(&mut rig.link, &table, &cfg.file.acquire);
    let got = match loaded {
        Err(e) => Err(anyhow::anyhow!("loading the target table: {e}")),
        Ok(()) => {
            if let Some(s) = &rig.sim {
                let poses = crate::hw::sim::target::board_poses(
                    &board,
                    index + 1,
                    30.0,
                    [3.0, 2.5, 4.0],
                    s.rig.params.seed,
                );
                s.rig.show_target(&board, &poses[index], &table);
            }
            let got = crate::acquire::acquire_frames(
                &mut rig.link,
                &mut rig.cameras,
                table.len(),
                &rig.calibration,
                &cfg.file.acquire,
            );
            if let Some(s) = &rig.sim {
                s.rig.hide_target();
            }
            match &got {
                Err((
                    crate::acquire::AcquireError::Projector(
                        crate::hw::projector::ProjectorError::Io { .. },
                    ),
                    _,
                )) => rig.link_broken = true,
                Err((e, _)) if e.needs_reopen() => rig.broken = true,
                _ => {}
            }
            got.map_err(|(e, _)| anyhow::anyhow!("{e}"))
        }
    };
    // Whatever happened, the scan table goes back; if it cannot, the next scan reopens the rig
    // (which loads it).
    let restored = crate::acquire::configure(&mut rig.link, &schedule, &cfg.file.acquire);
    if restored.is_err() {
        rig.link_broken = true;
    }
    sh.set(|s| s.capturing = false);
    sh.beat();
    let (frames, _, wall_ms) = got?;
    restored.context("loading the scan table back")?;
    let truth = rig.sim.as_ref().map(|s| s.rig.calibration.clone());
    let m = add_pose(&dir, &m, &name, &frames, truth.as_ref())?;
    let cameras: Vec<serde_json::Value> = m
        .cameras
        .iter()
        .zip(&frames)
        .map(|(c, f)| {
            let white: Vec<f32> = match &f[0].pixels {
                crate::types::Pixels::U8(v) => v.iter().map(|&x| x as f32).collect(),
                crate::types::Pixels::U16(v) => v.iter().map(|&x| x as f32 / 257.0).collect(),
            };
            let gray = crate::algo::target::Gray {
                width: c.width as usize,
                height: c.height as usize,
                pixels: &white,
            };
            match crate::algo::target::detect(&gray, &board) {
                Ok(_) => serde_json::json!({ "id": c.id, "board_found": true }),
                Err(e) => {
                    serde_json::json!({ "id": c.id, "board_found": false, "why": e.to_string() })
                }
            }
        })
        .collect();
    Ok(serde_json::json!({
        "ok": true,
        "session": dir,
        "pose": name,
        "poses": m.poses.len(),
        "capture_ms": wall_ms,
        "cameras": cameras,
    }))
}

/// One idle status query of the projector; its answer (or silence) goes into the status.
fn check_projector(rig: &mut Rig, sh: &Shared) {
    if rig.link_broken {
        return; // the next scan reopens the rig
    }
    let was_ok = sh.status().projector_ok;
    match rig.link.request(Op::Status, &[]) {
        Ok(_) => {
            if !was_ok {
                tracing::info!("projector {}: answering again", rig.link.device());
                sh.set(|s| s.projector_ok = true);
            }
        }
        Err(e) => {
            if was_ok {
                tracing::warn!("idle status check: {e}");
            }
            if matches!(e, crate::hw::projector::ProjectorError::Io { .. }) {
                rig.link_broken = true;
            }
            sh.set(|s| {
                s.projector_ok = false;
                s.last_error = Some(e.to_string());
            });
        }
    }
}

fn capture_one(
    cfg: &Arc<Config>,
    rig: &mut Rig,
    sim_rig: &Option<Arc<SimRig>>,
    sh: &Shared,
    req: ScanRequest,
    proc_tx: &Sender<(ScanRequest, Capture, Arc<Config>)>,
) {
    sh.set(|s| {
        s.queued = s.queued.saturating_sub(1);
        s.capturing = true;
    });
    tracing::info!("scan {}: capturing ({:?})", req.number, req.trigger);
    let reopened = if rig.link_broken {
        tracing::info!("reopening the rig after a link failure");
        match Rig::open(cfg, sim_rig.clone()) {
            Ok(r) => {
                *rig = r;
                *sh.sim.lock().unwrap_or_else(|e| e.into_inner()) =
                    rig.sim.as_ref().map(|s| (s.shared(), s.rig.clone()));
                Ok(())
            }
            Err(e) => Err(e),
        }
    } else if rig.broken {
        tracing::info!("reopening the cameras");
        rig.recover(cfg)
    } else {
        Ok(())
    };
    let result = match reopened {
        Ok(()) => rig.capture(cfg).map_err(|(e, n)| (format!("{e}"), n)),
        Err(e) => Err((format!("{e:#}"), 0)),
    };
    let (discarded, bad) = rig.link.link_errors();
    sh.set(|s| {
        s.capturing = false;
        s.link_discarded_bytes = discarded;
        s.link_bad_frames = bad;
    });
    match result {
        Ok(c) => {
            sh.set(|s| {
                s.capture_retries += (c.attempts - 1) as u64;
                s.projector_ok = true;
            });
            sh.beat();
            // Blocks while the processing stages are full: backpressure, not a drop.
            if let Err(e) = proc_tx.send((req, c, cfg.clone())) {
                let (req, _, _) = e.into_inner();
                fail(sh, req, "the processing stages stopped".into(), 0);
            }
        }
        Err((e, attempts)) => fail(sh, req, e, attempts),
    }
}

/// Processes captures one at a time, each on its own worker thread watched against
/// `daemon.processing_budget_ms`: a worker past it fails its scan naming the stage it is in, is
/// cancelled (it writes nothing when it gets to the folder) and left to end on its own, and the
/// loop goes on with the next capture.
/// A scan in the processing stages, as the daemon sees it.
struct Job {
    slot: crate::progress::StageSlot,
    scan: crate::app::ScanJob,
}

/// What the collector needs of a scan it is waiting for.
struct InFlight {
    seq: u64,
    req: ScanRequest,
    attempts: u32,
    capture_ms: f64,
    cfg: Arc<Config>,
    slot: crate::progress::StageSlot,
    started: Instant,
}

/// Feeds captures into the chain of processing stages (decode → merge → unwrap → render →
/// write, one thread each, rendezvous channels), and hands each scan to the collector,
/// which reports the outcomes in trigger order. A full chain blocks this thread, and so the
/// capture thread behind it: back-pressure up to the scan queue.
fn process_loop(
    processor: Processor,
    sh: &Arc<Shared>,
    rx: Receiver<(ScanRequest, Capture, Arc<Config>)>,
    retry_tx: &Sender<ScanRequest>,
) {
    let processor = Arc::new(processor);
    let stages: Vec<(&'static str, crate::pipeline::StageFn<Job>)> = ScanStage::ALL
        .into_iter()
        .map(|stage| {
            let (p, sh) = (processor.clone(), sh.clone());
            let f: crate::pipeline::StageFn<Job> =
                Arc::new(move |job: Job| daemon_stage(stage, &p, &sh, job));
            (stage.name(), f)
        })
        .collect();
    // Rendezvous channels (capacity 0): a scan moves on only when the next stage takes it, so
    // at most one scan per stage is in flight (each holds its frames, ~45 MB on the default rig).
    let chain = match crate::pipeline::Chain::new(0, stages) {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("cannot start the processing stages: {e}");
            return;
        }
    };
    let crate::pipeline::Chain {
        input,
        output,
        control,
    } = chain;
    let (meta_tx, meta_rx) = crossbeam_channel::unbounded::<InFlight>();
    // One token per scan in the stages: at most `daemon.pipeline_depth` (read at start).
    let depth = sh
        .config()
        .file
        .daemon
        .pipeline_depth
        .clamp(1, ScanStage::ALL.len());
    let (token_tx, token_rx) = bounded::<()>(depth);
    let collector = {
        let (sh, retry_tx) = (sh.clone(), retry_tx.clone());
        std::thread::Builder::new()
            .name("collector".into())
            .spawn(move || collect(&sh, &control, &output, &meta_rx, &token_rx, &retry_tx))
    };
    let collector = match collector {
        Ok(c) => c,
        Err(e) => {
            tracing::error!("cannot start the collector: {e}");
            return;
        }
    };
    for (seq, (req, cap, cfg)) in (1u64..).zip(rx) {
        // A finger named by the command labels this scan only.
        let cfg = match req.finger {
            Some(f) if f != cfg.file.output.finger => {
                let mut c = (*cfg).clone();
                c.file.output.finger = f;
                Arc::new(c)
            }
            _ => cfg,
        };
        let slot = crate::progress::StageSlot::default();
        let job = Job {
            slot: slot.clone(),
            scan: crate::app::ScanJob::new(
                cfg.clone(),
                Arc::new(cap.frames),
                cap.wall_ms,
                cfg.file.output.spool_dir.clone(),
                cfg.file.daemon.record_frames,
            ),
        };
        if token_tx.send(()).is_err() {
            break;
        }
        sh.in_flight.fetch_add(1, Ordering::SeqCst);
        sh.set(|s| s.processing = true);
        let _ = meta_tx.send(InFlight {
            seq,
            req,
            attempts: cap.attempts,
            capture_ms: cap.wall_ms,
            cfg,
            slot,
            started: Instant::now(),
        });
        if input
            .send(crate::pipeline::Ticket { seq, job: Ok(job) })
            .is_err()
        {
            break;
        }
    }
    drop(input);
    drop(meta_tx);
    let _ = collector.join();
}

/// One stage of one scan, on the stage's thread: the scan's slot names the stage for the budget;
/// a scan the collector has cancelled is not run further (and counts as no longer overdue once
/// its stage returns).
fn daemon_stage(stage: ScanStage, processor: &Processor, sh: &Shared, job: Job) -> Result<Job> {
    crate::progress::track(job.slot.clone());
    let Job { slot, scan } = job;
    let end_overdue = |how: String| {
        sh.overdue.fetch_sub(1, Ordering::SeqCst);
        tracing::warn!("an overdue scan's processing ended ({how})");
    };
    if crate::progress::lock(&slot).cancelled {
        end_overdue(format!("cancelled before stage {}", stage.name()));
        bail!("cancelled: past daemon.processing_budget_ms");
    }
    let r = if crate::progress::take_failure(stage.name()) {
        Err(anyhow::anyhow!("stage {}: injected failure", stage.name()))
    } else {
        crate::app::run_stage(stage, processor, scan)
    };
    // Done and cancelled are decided under the slot's lock: either the collector cancelled
    // first (and counted it overdue) or it sees `done` and waits for the result.
    let cancelled = {
        let mut st = crate::progress::lock(&slot);
        if stage == ScanStage::Write || r.is_err() {
            st.done = true;
        }
        st.cancelled
    };
    if cancelled {
        end_overdue(match &r {
            Ok(_) if stage == ScanStage::Write => "it had committed".to_string(),
            Ok(_) => format!("after stage {}", stage.name()),
            Err(e) => format!("{e:#}"),
        });
        bail!("cancelled: past daemon.processing_budget_ms");
    }
    r.map(|scan| Job { slot, scan })
}

/// Reports the scans' outcomes in trigger order. Each scan must come out of the chain within
/// `daemon.processing_budget_ms` of the later of its start and the previous scan's completion
/// (so the time it overlapped an earlier scan is free); one that does not is failed naming the
/// stage it is in, and that stage's worker is abandoned to finish alone, so the scans behind it
/// go on.
fn collect(
    sh: &Arc<Shared>,
    control: &crate::pipeline::ChainControl<Job>,
    output: &Receiver<crate::pipeline::Ticket<Job>>,
    meta: &Receiver<InFlight>,
    tokens: &Receiver<()>,
    retry_tx: &Sender<ScanRequest>,
) {
    let mut arrived: std::collections::BTreeMap<u64, Result<Job>> = Default::default();
    let mut last_done = Instant::now();
    for m in meta.iter() {
        let InFlight {
            seq,
            req,
            attempts,
            capture_ms,
            cfg,
            slot,
            started,
        } = m;
        let budget = Duration::from_millis(cfg.file.daemon.processing_budget_ms);
        let deadline = started.max(last_done) + budget;
        let mut patient = false;
        let r: Result<PathBuf> = loop {
            if let Some(r) = arrived.remove(&seq) {
                break r.and_then(|j| {
                    j.scan
                        .folder
                        .ok_or_else(|| anyhow::anyhow!("the write stage wrote no folder"))
                });
            }
            let got = if patient {
                output
                    .recv()
                    .map_err(|_| crossbeam_channel::RecvTimeoutError::Disconnected)
            } else {
                output.recv_timeout(deadline.saturating_duration_since(Instant::now()))
            };
            match got {
                Ok(t) => {
                    arrived.insert(t.seq, t.job);
                }
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => {
                    break Err(anyhow::anyhow!("the processing stages stopped"));
                }
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => {
                    let mut st = crate::progress::lock(&slot);
                    if st.committing || st.done {
                        // Writing the folder already, or finished just now: wait for it
                        // (bounded by the disk).
                        patient = true;
                        continue;
                    }
                    st.cancelled = true;
                    sh.overdue.fetch_add(1, Ordering::SeqCst);
                    let name = if st.name.is_empty() { "start" } else { st.name };
                    drop(st);
                    control.abandon(seq);
                    break Err(anyhow::anyhow!(
                        "processing exceeded daemon.processing_budget_ms = {} ms in stage {name}",
                        budget.as_millis()
                    ));
                }
            }
        };
        // An abandoned scan's result, should it still come, is not wanted.
        arrived.retain(|s, _| *s > seq);
        last_done = Instant::now();
        let _ = tokens.try_recv();
        if sh.in_flight.fetch_sub(1, Ordering::SeqCst) == 1 {
            sh.set(|s| s.processing = false);
        }
        let cap = CaptureMeta {
            attempts,
            wall_ms: capture_ms,
        };
        match r {
            Ok(folder) => {
                let latency_ms = req.queued.elapsed().as_secs_f64() * 1e3;
                tracing::info!(
                    "scan {} ok: {} ({} attempt(s), capture {:.0} ms, trigger to print {:.0} ms)",
                    req.number,
                    folder.display(),
                    cap.attempts,
                    cap.wall_ms,
                    latency_ms
                );
                let outcome = Outcome {
                    ok: true,
                    scan: req.number,
                    trigger: req.trigger,
                    folder: Some(folder.clone()),
                    error: None,
                    attempts: cap.attempts,
                    capture_ms: cap.wall_ms,
                    latency_ms,
                };
                sh.set(|s| {
                    s.scans_ok += 1;
                    s.last_scan = Some(folder);
                });
                if let Some(r) = req.reply {
                    let _ = r.send(outcome);
                }
            }
            Err(e) if moved(&e) => {
                let error = format!("{e:#}");
                if req.moved < cfg.file.acquire.motion_retries
                    && !sh.shutdown.load(Ordering::SeqCst)
                {
                    // Captured again at the back of the queue: the scan keeps its number and
                    // its requester, who hears of it once it succeeds or runs out of retries.
                    tracing::warn!(
                        "scan {}: {error}; capturing again ({} of acquire.motion_retries = {})",
                        req.number,
                        req.moved + 1,
                        cfg.file.acquire.motion_retries
                    );
                    let req = ScanRequest {
                        moved: req.moved + 1,
                        ..req
                    };
                    match retry_tx.try_send(req) {
                        Ok(()) => sh.set(|s| {
                            s.queued += 1;
                            s.motion_retries += 1;
                        }),
                        Err(e) => {
                            let why = match e {
                                TrySendError::Full(_) => "the scan queue is full",
                                TrySendError::Disconnected(_) => "the daemon is stopping",
                            };
                            fail(
                                sh,
                                e.into_inner(),
                                format!("{error} (not captured again: {why})"),
                                cap.attempts,
                            )
                        }
                    }
                } else {
                    let captures = req.moved + 1;
                    fail(
                        sh,
                        req,
                        format!(
                            "{error} ({captures} capture(s), acquire.motion_retries = {})",
                            cfg.file.acquire.motion_retries
                        ),
                        cap.attempts,
                    )
                }
            }
            Err(e) => fail(sh, req, format!("{e:#}"), cap.attempts),
        }
    }
}

/// What the outcome report needs of a capture.
struct CaptureMeta {
    attempts: u32,
    wall_ms: f64,
}

/// Whether a scan failed because the finger moved more than `decode.max_motion_px` allows.
fn moved(e: &anyhow::Error) -> bool {
    use crate::algo::phase::DecodeError;
    use crate::pipeline::PipelineError;
    e.chain().any(|c| {
        matches!(
            c.downcast_ref::<PipelineError>(),
            Some(PipelineError::Decode {
                error: DecodeError::Motion { .. },
                ..
            })
        )
    })
}

/// Most control connections served at once (each one thread); more are answered "busy" and
/// closed by the accepting thread.
pub const MAX_CTL_CLIENTS: usize = 16;
/// Longest command line, bytes; a longer one is answered with an error (not echoed) and its
/// connection closed after at most this much was read.
pub const MAX_CTL_LINE: usize = crate::ctl::MAX_LINE;
/// How long a connection may take to send its line.
const CTL_LINE_TIMEOUT: Duration = Duration::from_secs(2);

fn control_loop(listener: UnixListener, sh: &Arc<Shared>, tx: &Sender<ScanRequest>) {
    let active = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    while !sh.shutdown.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((mut stream, _)) => {
                if active.load(Ordering::SeqCst) >= MAX_CTL_CLIENTS {
                    // Answered without a thread; a client that does not read is not waited for.
                    let _ = stream.set_nonblocking(true);
                    let _ = reply_json(
                        &mut stream,
                        &err_json(format!(
                            "busy: {MAX_CTL_CLIENTS} control connections are open, try again"
                        )),
                    );
                    continue;
                }
                active.fetch_add(1, Ordering::SeqCst);
                let (sh, tx, act) = (sh.clone(), tx.clone(), active.clone());
                let spawned = std::thread::Builder::new()
                    .name("control-conn".into())
                    .spawn(move || {
                        if let Err(e) = serve(stream, &sh, &tx) {
                            tracing::debug!("control connection: {e}");
                        }
                        act.fetch_sub(1, Ordering::SeqCst);
                    });
                if spawned.is_err() {
                    active.fetch_sub(1, Ordering::SeqCst);
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => {
                tracing::warn!("control socket: {e}");
                std::thread::sleep(Duration::from_millis(200));
            }
        }
    }
}

fn reply_json(stream: &mut UnixStream, v: &serde_json::Value) -> std::io::Result<()> {
    let mut line = serde_json::to_vec(v)?;
    line.push(b'\n');
    stream.write_all(&line)
}

fn err_json(e: impl std::fmt::Display) -> serde_json::Value {
    serde_json::json!({ "ok": false, "error": e.to_string() })
}

/// One control connection: one command line in, one JSON line out.
fn serve(mut stream: UnixStream, sh: &Shared, tx: &Sender<ScanRequest>) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_read_timeout(Some(CTL_LINE_TIMEOUT))?;
    stream.set_write_timeout(Some(CTL_LINE_TIMEOUT))?;
    let mut raw = Vec::new();
    let read = BufReader::new(std::io::Read::take(&stream, MAX_CTL_LINE as u64 + 1))
        .read_until(b'\n', &mut raw);
    if let Err(e) = read {
        let why = if matches!(
            e.kind(),
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
        ) {
            format!("no command line within {} s", CTL_LINE_TIMEOUT.as_secs())
        } else {
            format!("cannot read the command: {e}")
        };
        return reply_json(&mut stream, &err_json(why));
    }
    let cmd = match crate::ctl::parse(&raw) {
        Ok(cmd) => cmd,
        Err(e) => return reply_json(&mut stream, &err_json(e)),
    };
    let v = match cmd {
        Command::Status => {
            let mut s = sh.status().clone();
            s.uptime_s = sh.started.elapsed().as_secs_f64();
            s.rss_kib = rss_kib();
            s.heap_kib = (crate::bench::heap_live() / 1024) as u64;
            serde_json::json!({ "ok": true, "status": s })
        }
        Command::Scan(finger) => {
            let (rtx, rrx) = bounded(1);
            match sh.enqueue(tx, Trigger::Control, Some(rtx), finger) {
                Ok(_) => match rrx.recv() {
                    Ok(o) => serde_json::to_value(&o)?,
                    Err(_) => err_json("the daemon stopped before the scan finished"),
                },
                Err(e) => err_json(e),
            }
        }
        Command::CalibrateCapture(session) => {
            let (rtx, rrx) = bounded(1);
            let job = TargetJob {
                session,
                reply: rtx,
            };
            match sh.target_tx.try_send(job) {
                Ok(()) => rrx
                    .recv()
                    .unwrap_or_else(|_| err_json("the daemon stopped before the capture ended")),
                Err(TrySendError::Full(_)) => err_json("busy: a target capture is already waiting"),
                Err(TrySendError::Disconnected(_)) => err_json("the daemon is stopping"),
            }
        }
        Command::Trigger(finger) => match sh.enqueue(tx, Trigger::Control, None, finger) {
            Ok(n) => serde_json::json!({ "ok": true, "scan": n, "queued": true }),
            Err(e) => err_json(e),
        },
        Command::Inject(fault) => match inject(sh, &fault) {
            Ok(what) => serde_json::json!({ "ok": true, "injected": what }),
            Err(e) => err_json(e),
        },
        Command::Reload => match reload(sh) {
            Ok(()) => serde_json::json!({ "ok": true, "reloaded": sh.config().source }),
            Err(e) => {
                tracing::error!("reload refused, keeping the running config: {e}");
                err_json(e)
            }
        },
        Command::Clear => match inject(sh, &Fault::Clear) {
            Ok(_) => serde_json::json!({ "ok": true }),
            Err(e) => err_json(e),
        },
    };
    reply_json(&mut stream, &v)
}

/// Rereads the config file. Everything but the devices, the rig and the socket takes effect
/// from the next scan; a change to those is refused (restart the daemon), as is a file that does
/// not parse or validate. Either way a refusal keeps the running config.
fn reload(sh: &Shared) -> Result<(), String> {
    let new = Config::load(sh.config_path.as_deref()).map_err(|e| e.to_string())?;
    let old = sh.config();
    let (a, b) = (&old.file, &new.file);
    let fixed = [
        ("rig", a.rig == b.rig),
        ("calibration", a.calibration == b.calibration),
        ("projector", a.projector == b.projector),
        ("cameras", a.cameras == b.cameras),
        ("patterns", a.patterns == b.patterns),
        ("sim", a.sim == b.sim),
        ("daemon.socket", a.daemon.socket == b.daemon.socket),
        ("daemon.queue", a.daemon.queue == b.daemon.queue),
    ];
    if let Some((key, _)) = fixed.iter().find(|(_, same)| !same) {
        return Err(format!(
            "{}: {key} changed; restart the daemon to apply it",
            new.source
        ));
    }
    *sh.config.lock().unwrap_or_else(|e| e.into_inner()) = Arc::new(new);
    tracing::info!("config reloaded from {}", sh.config().source);
    Ok(())
}

/// Applies a parsed fault to the simulated rig (its camera ids resolved here).
fn inject(sh: &Shared, fault: &Fault) -> Result<String, String> {
    let guard = sh.sim.lock().unwrap_or_else(|e| e.into_inner());
    let Some((dev, rig)) = guard.as_ref() else {
        return Err("fault injection needs the simulated rig (rig = \"sim\")".into());
    };
    let camera = |id: &str| -> Result<usize, String> {
        rig.calibration
            .cameras
            .iter()
            .position(|c| c.id == id)
            .ok_or_else(|| format!("no camera {id:?} on the simulated rig"))
    };
    let mut f = dev.faults();
    // Counts are bounded by `ctl::MAX_FAULT_COUNT`, so the sums cannot overflow.
    match fault {
        Fault::Clear => {
            *f = Faults::default();
            crate::progress::set_stall(None);
            crate::progress::set_failure(None);
        }
        Fault::Fail(stage) => crate::progress::set_failure(Some(stage)),
        Fault::Stall(stage, ms) => {
            crate::progress::set_stall(Some(((*stage).into(), Duration::from_millis(*ms))))
        }
        Fault::Garbage(n) => f.garbage_before_replies = f.garbage_before_replies.saturating_add(*n),
        Fault::DropReply(n) => f.drop_replies = f.drop_replies.saturating_add(*n),
        Fault::Silent => f.silent = true,
        Fault::Error(op) => {
            f.error_on = Some(
                (0u8..=0xFF)
                    .filter_map(Op::from_u8)
                    .find(|o| format!("{o:?}").eq_ignore_ascii_case(op))
                    .ok_or_else(|| format!("no projector command {op:?}"))?,
            )
        }
        Fault::LateSwitchMs(ms) => f.late_switch_us = ms * 1000,
        Fault::Finger => f.finger_events = f.finger_events.saturating_add(1),
        Fault::DropFrame(cam, n) => {
            let c = f.cameras.entry(camera(cam)?).or_default();
            c.drop_frames = c.drop_frames.saturating_add(*n)
        }
        Fault::Lossy(cam, k) => f.cameras.entry(camera(cam)?).or_default().drop_every = *k,
        Fault::CameraTimeout(cam) => f.cameras.entry(camera(cam)?).or_default().timeout = true,
        Fault::CameraGone(cam) => f.cameras.entry(camera(cam)?).or_default().gone = true,
    }
    let what = format!("{fault:?}");
    tracing::warn!("fault injected: {what}");
    Ok(what)
}

/// `rollscan ctl`: sends one command to a running daemon and prints its JSON reply; Ok(false)
/// when the daemon answered with `"ok": false`.
pub fn ctl(socket: &Path, command: &[String]) -> Result<bool> {
    let mut s = UnixStream::connect(socket).with_context(|| {
        format!(
            "daemon.socket {}: cannot connect (is the daemon running?)",
            socket.display()
        )
    })?;
    s.write_all(format!("{}\n", command.join(" ")).as_bytes())?;
    let mut reply = String::new();
    BufReader::new(&s)
        .read_line(&mut reply)
        .with_context(|| format!("{}: no reply", socket.display()))?;
    let v: serde_json::Value = serde_json::from_str(reply.trim())
        .with_context(|| format!("{}: malformed reply {reply:?}", socket.display()))?;
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(v.get("ok").and_then(|b| b.as_bool()) == Some(true))
}
