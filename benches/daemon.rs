//! The daemon's speed and memory on the default 3-camera simulated rig (docs/benchmarks.md):
//!
//! ```text
//! cargo bench --bench daemon [-- SCANS]     # SCANS for the memory run, default 200
//! ROLLSCAN_BENCH_THREADS=4 cargo bench --bench daemon -- 30   # the daemon's pool at 4 threads
//! ROLLSCAN_BENCH_DEPTH=5 cargo bench --bench daemon -- 30     # daemon.pipeline_depth (default 2)
//! ```
//!
//! Starts the built `rollscan daemon` (built-in config with `sim.prerendered_captures = 3`, so
//! the simulated cameras serve frames rendered once at start, at the projector's pace, and the
//! renderer is not what is measured; `daemon.queue = 4`; its own socket and spool), then
//! 1. latency: 20 scans one after another, trigger to committed scan folder (print.png included)
//!    against the capture time of each;
//! 2. throughput under continuous triggering: four clients (daemon.queue) keep every stage busy for 30 scans;
//! 3. memory: SCANS consecutive scans under continuous triggering, resident set sampled every 10.
//!
//! Scan folders are removed as they arrive. Figures are wall-clock on a shared machine: run it
//! idle and read medians.

use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn ctl(socket: &Path, cmd: &str) -> Value {
    let mut s = UnixStream::connect(socket).expect("connect to the daemon");
    s.write_all(format!("{cmd}\n").as_bytes()).unwrap();
    let mut line = String::new();
    BufReader::new(&s).read_line(&mut line).unwrap();
    serde_json::from_str(&line).unwrap()
}

fn scan(socket: &Path) -> Value {
    let v = ctl(socket, "scan");
    if v["ok"] != true {
        eprintln!("scan failed: {v}");
    }
    if let Some(f) = v["folder"].as_str() {
        let _ = std::fs::remove_dir_all(f);
    }
    v
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// (resident set, live heap) in KiB.
fn memory(socket: &Path) -> (u64, u64) {
    let s = ctl(socket, "status")["status"].clone();
    (
        s["rss_kib"].as_u64().unwrap(),
        s["heap_kib"].as_u64().unwrap(),
    )
}

/// `n` scans with `clients` clients each waiting on its own scan (so the queue stays full);
/// returns (wall seconds, RSS samples every 10 scans).
/// (scans done, (resident set, live heap) KiB).
type Sample = (usize, (u64, u64));

fn continuous(socket: &Path, n: usize, clients: usize) -> (f64, Vec<Sample>) {
    let done = std::sync::atomic::AtomicUsize::new(0);
    let samples = std::sync::Mutex::new(Vec::new());
    let t0 = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..clients {
            s.spawn(|| {
                loop {
                    let k = done.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    if k >= n {
                        return;
                    }
                    scan(socket);
                    if (k + 1) % 10 == 0 {
                        samples.lock().unwrap().push((k + 1, memory(socket)));
                    }
                }
            });
        }
    });
    let mut v = samples.into_inner().unwrap();
    v.sort();
    (t0.elapsed().as_secs_f64(), v)
}

fn main() {
    let scans: usize = std::env::args()
        .skip(1)
        .find_map(|a| a.parse().ok())
        .unwrap_or(200);
    let dir = std::env::temp_dir().join(format!("rollscan-bench-daemon-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let socket: PathBuf = dir.join("control.sock");
    let config = dir.join("bench.toml");
    std::fs::write(
        &config,
        "[sim]\nprerendered_captures = 3\n\n[daemon]\nqueue = 4\n",
    )
    .unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rollscan"));
    if let Ok(t) = std::env::var("ROLLSCAN_BENCH_THREADS") {
        cmd.env("RAYON_NUM_THREADS", t);
    }
    let mut child = cmd
        .args([
            "-q",
            "--config",
            config.to_str().unwrap(),
            "daemon",
            "--socket",
            socket.to_str().unwrap(),
        ])
        .current_dir(&dir)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !socket.exists() {
        assert!(t0.elapsed() < Duration::from_secs(300), "daemon not ready");
        std::thread::sleep(Duration::from_millis(50));
    }
    let (r0, h0) = memory(&socket);
    println!(
        "daemon ready in {:.1} s (rig built, truth computed); RSS {} KiB, live heap {} KiB",
        t0.elapsed().as_secs_f64(),
        r0,
        h0
    );
    scan(&socket); // warm-up

    let (mut lat, mut cap, mut over) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..20 {
        let v = scan(&socket);
        if v["ok"] != true {
            continue;
        }
        let (l, c) = (
            v["latency_ms"].as_f64().unwrap(),
            v["capture_ms"].as_f64().unwrap(),
        );
        lat.push(l);
        cap.push(c);
        over.push(l - c);
    }
    let max_over = over.iter().cloned().fold(0.0, f64::max);
    println!(
        "latency, 20 scans one at a time: trigger→print median {:.0} ms, capture median {:.0} ms, \
         latency − capture median {:.0} ms (max {:.0} ms)",
        median(&mut lat),
        median(&mut cap),
        median(&mut over),
        max_over
    );

    let (secs, _) = continuous(&socket, 30, 4);
    println!(
        "throughput, continuous triggering (4 clients, every stage busy): 30 scans in {secs:.1} s = \
         {:.2} scans/s ({:.0} ms per scan)",
        30.0 / secs,
        secs * 1e3 / 30.0
    );

    let (secs, samples) = continuous(&socket, scans, 4);
    println!(
        "memory, {scans} consecutive scans in {secs:.0} s: after n scans, resident set and live \
         heap (KiB; sampled mid-pipeline, so the heap includes the scans in flight):"
    );
    for (n, (rss, heap)) in &samples {
        println!("  {n:>4}  {rss:>8}  {heap:>8}");
    }
    let heaps: Vec<f64> = samples.iter().map(|s| s.1.1 as f64).collect();
    let idle = memory(&socket);
    println!(
        "live heap over the run: min {:.0}, max {:.0} KiB; idle after the run: RSS {} KiB, heap {} KiB",
        heaps.iter().cloned().fold(f64::INFINITY, f64::min),
        heaps.iter().cloned().fold(0.0, f64::max),
        idle.0,
        idle.1
    );
    let st = ctl(&socket, "status")["status"].clone();
    println!(
        "status: {} ok, {} failed, {} retries",
        st["scans_ok"], st["scans_failed"], st["capture_retries"]
    );
    // SAFETY: kill(2) on our own child.
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    let code = child.wait().unwrap();
    println!("daemon exit: {code}");
    let _ = std::fs::remove_dir_all(&dir);
}
