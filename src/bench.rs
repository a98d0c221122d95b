//! `rollscan bench`: the benchmark harness behind docs/benchmarks.md.
//!
//! Times decode + triangulation for one camera on one core and for the whole 3-camera scan
//! (decode, triangulate, merge) on every core, as medians over repeated runs, and measures heap:
//! the binary installs [`CountingAlloc`], so the peak of live heap bytes during a stage is exact.

use crate::app::SimScanner;
use crate::config::Config;
use crate::pipeline::{self, StageTime};
use anyhow::Result;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

/// The system allocator, counting live and peak heap bytes.
pub struct CountingAlloc;

unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        // SAFETY: forwarded unchanged to the system allocator.
        let p = unsafe { System.alloc(layout) };
        if !p.is_null() {
            let now = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
            PEAK.fetch_max(now, Ordering::Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded unchanged to the system allocator.
        unsafe { System.dealloc(ptr, layout) };
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
    }
}

/// Live heap bytes now (0 unless the binary installed [`CountingAlloc`]).
pub fn heap_live() -> usize {
    LIVE.load(Ordering::Relaxed)
}

/// Resets the peak to the current live size and returns it.
pub fn heap_reset_peak() -> usize {
    let live = LIVE.load(Ordering::Relaxed);
    PEAK.store(live, Ordering::Relaxed);
    live
}

pub fn heap_peak() -> usize {
    PEAK.load(Ordering::Relaxed)
}

/// The process's peak resident set (VmHWM), bytes.
pub fn peak_rss() -> Option<usize> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: usize = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// User + system CPU time of the whole process so far, ms (`getrusage`): over a scan, how much
/// of the cores' time the scan used (its wall time × the threads would be all of it).
fn process_cpu_ms() -> f64 {
    // SAFETY: getrusage writes only the struct it is given, which is zeroed and owned here.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return f64::NAN;
    }
    let ms = |t: libc::timeval| t.tv_sec as f64 * 1e3 + t.tv_usec as f64 * 1e-3;
    ms(u.ru_utime) + ms(u.ru_stime)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn stage_ms(stages: &[StageTime], prefix: &str) -> f64 {
    stages
        .iter()
        .filter(|s| s.stage.starts_with(prefix))
        .map(|s| s.wall_ms)
        .sum()
}

const MB: f64 = 1024.0 * 1024.0;

pub fn run(cfg: &Config, repeat: usize, latency_only: bool) -> Result<()> {
    let repeat = repeat.max(1);
    let scanner = SimScanner::new(cfg, None)?;
    let t0 = Instant::now();
    let fs = scanner.rig.capture(0);
    let capture_ms = t0.elapsed().as_secs_f64() * 1e3;
    if latency_only {
        return latency(cfg, &fs, &scanner.prepared, repeat);
    }
    let params = cfg.process_params();
    let cam = fs.calibration.cameras.len() / 2;
    let dev = &fs.calibration.cameras[cam].model;
    let frames_bytes: usize = fs
        .frames
        .iter()
        .flatten()
        .map(|f| f.pixels.len() * f.pixels.bit_depth() as usize / 8)
        .sum();

    // One camera, one core.
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let (mut dec, mut tri, mut tot) = (Vec::new(), Vec::new(), Vec::new());
    let mut cam_heap = 0;
    for _ in 0..repeat {
        let base = heap_reset_peak();
        let mut stages = Vec::new();
        let r = one.install(|| {
            pipeline::decode_camera(&fs, &scanner.prepared, cam, &params, &mut stages)
        })?;
        cam_heap = cam_heap.max(heap_peak() - base);
        drop(r);
        let (d, t) = (
            stage_ms(&stages, "decode"),
            stage_ms(&stages, "triangulate"),
        );
        dec.push(d);
        tri.push(t);
        tot.push(d + t);
    }

    // The whole scan, all cores.
    let threads = rayon::current_num_threads();
    let (mut sd, mut st, mut sm, mut stot) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut scan_heap = 0;
    let mut points = 0;
    for _ in 0..repeat {
        let base = heap_reset_peak();
        let t0 = Instant::now();
        let r = pipeline::process(&fs, &scanner.prepared, &params)?;
        stot.push(t0.elapsed().as_secs_f64() * 1e3);
        scan_heap = scan_heap.max(heap_peak() - base);
        sd.push(stage_ms(&r.stages, "decode"));
        st.push(stage_ms(&r.stages, "triangulate"));
        sm.push(stage_ms(&r.stages, "merge"));
        points = r.cloud.len();
    }
    println!(
        "rollscan bench — median of {repeat} runs; heap peaks are bytes allocated by the stage"
    );
    println!();
    println!(
        "| run | threads | decode ms | triangulate ms | merge ms | total ms (min) | stage heap peak MB |"
    );
    println!("|---|---|---|---|---|---|---|");
    println!(
        "| one camera ({}×{}, {} frames) | 1 | {:.1} | {:.1} | – | {:.1} ({:.1}) | {:.1} |",
        dev.width,
        dev.height,
        fs.schedule.frame_count(),
        median(dec),
        median(tri),
        median(tot.clone()),
        min(&tot),
        cam_heap as f64 / MB
    );
    println!(
        "| whole scan ({} cameras, {} points) | {threads} | {:.1} | {:.1} | {:.1} | {:.1} ({:.1}) | {:.1} |",
        fs.frames.len(),
        points,
        median(sd),
        median(st),
        median(sm),
        median(stot.clone()),
        min(&stot),
        scan_heap as f64 / MB
    );
    println!();
    println!(
        "| unwrap (surface) | threads | points | unwrap ms | render ms | total ms (min) | stage heap peak MB |"
    );
    println!("|---|---|---|---|---|---|---|");
    let mut last_print = None;
    for stride in [2u32, 1] {
        let mut p = params;
        p.merge.stride = stride;
        let cloud = pipeline::process(&fs, &scanner.prepared, &p)?.cloud;
        let (mut un, mut re, mut tot, mut heap) = (Vec::new(), Vec::new(), Vec::new(), 0);
        for _ in 0..repeat.min(5) {
            let base = heap_reset_peak();
            let mut stages = Vec::new();
            let out = crate::app::unwrap_and_render(
                &cloud.points,
                &cfg.file.unwrap,
                crate::app::ScanContext::of_scan(&cloud, &fs.calibration).as_ref(),
                &mut stages,
            )?;
            heap = heap.max(heap_peak() - base);
            last_print = Some(out.print);
            let (u, r) = (stage_ms(&stages, "unwrap"), stage_ms(&stages, "render"));
            un.push(u);
            re.push(r);
            tot.push(u + r);
        }
        println!(
            "| merge stride {stride} | {threads} | {} | {:.0} | {:.0} | {:.0} ({:.0}) | {:.1} |",
            cloud.len(),
            median(un),
            median(re),
            median(tot.clone()),
            min(&tot),
            heap as f64 / MB
        );
    }
    println!();
    if let Some(p) = last_print {
        wsq_table(&p, cfg, repeat)?;
        println!();
    }
    methods_table(cfg, &fs, &scanner, params, repeat)?;
    println!();
    println!("| k | normal variation (stride 2 cloud) | curvature-signal print NCC vs truth |");
    println!("|---|---|---|");
    {
        use crate::algo::{knn, normals};
        let mut p = params;
        p.merge.stride = 2;
        let cloud = pipeline::process(&fs, &scanner.prepared, &p)?.cloud;
        for k in [6usize, 9, 12, 16, 24, 32] {
            let nb = knn::find_neighbours(&cloud.points, &knn::KnnParams { k })?;
            let n =
                normals::estimate_normals(&cloud.points, &nb, &normals::NormalParams::default())?;
            let var = normals::normal_variation(&n, &nb);
            let mut u = cfg.file.unwrap;
            u.ridge_signal = crate::algo::unwrap::RidgeSignal::Curvature;
            u.knn.k = k;
            let out = crate::app::unwrap_and_render(&cloud.points, &u, None, &mut Vec::new())?;
            let mut rep = crate::app::UnwrapReport::empty(&out);
            scanner.measure_unwrap(&cloud, &out, &mut rep);
            println!(
                "| {k} | {var:.2e} | {:.3} |",
                rep.print_ncc.unwrap_or(f64::NAN)
            );
        }
    }
    println!();
    println!(
        "setup (ray casting the simulated finger, ray tables, truth geodesics): {:.0} ms; rendering one capture: {:.0} ms",
        scanner.setup_ms, capture_ms
    );
    println!(
        "frames of one capture: {:.1} MB; live heap with the simulator loaded: {:.1} MB",
        frames_bytes as f64 / MB,
        heap_live() as f64 / MB
    );
    if let Some(rss) = peak_rss() {
        println!(
            "peak resident set of the whole process (simulator included): {:.1} MB",
            rss as f64 / MB
        );
    }
    Ok(())
}

/// WSQ encode and decode of the print at `output.records.wsq_bitrate`: time, size, PSNR.
fn wsq_table(p: &crate::algo::unwrap::Print, cfg: &Config, repeat: usize) -> Result<()> {
    use crate::formats::{RecordImage, wsq};
    let img = RecordImage::of(p.width, p.height, p.ppi, &p.gray);
    let rate = cfg.file.output.records.wsq_bitrate as f32;
    let (mut enc, mut dec) = (Vec::new(), Vec::new());
    let (mut bytes, mut back) = (Vec::new(), Vec::new());
    for _ in 0..repeat.max(1) {
        let t0 = Instant::now();
        bytes = wsq::encode(
            &img.gray,
            img.width,
            img.height,
            p.ppi.round() as u32,
            rate,
            None,
        )?;
        enc.push(t0.elapsed().as_secs_f64() * 1e3);
        let t0 = Instant::now();
        back = wsq::decode(&bytes)?.pixels;
        dec.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    let px = (img.width * img.height) as f64;
    println!(
        "| WSQ of the print | pixels | bytes | bpp | ratio | encode ms (min) | decode ms (min) | PSNR dB |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    println!(
        "| {rate} bpp | {} × {} | {} | {:.3} | {:.1}:1 | {:.1} ({:.1}) | {:.1} ({:.1}) | {:.2} |",
        img.width,
        img.height,
        bytes.len(),
        bytes.len() as f64 * 8.0 / px,
        px / bytes.len() as f64,
        median(enc.clone()),
        min(&enc),
        median(dec.clone()),
        min(&dec),
        wsq::psnr(&img.gray, &back)
    );
    Ok(())
}

/// Every unwrap method on the default finger's cloud thinned to 220,000 points: grid
/// error against the truth geodesics (all pairs, local pairs, the thesis's Euclidean variant)
/// and the unwrap + render time (the print NCC is left out: the print is rendered from the same
/// per-point map it would be sampled through, so it does not tell maps apart) (median of `repeat.min(5)` runs). docs/algorithms.md
/// quotes this table.
fn methods_table(
    cfg: &Config,
    fs: &crate::types::FrameSet,
    scanner: &crate::app::SimScanner,
    params: crate::pipeline::ProcessParams,
    repeat: usize,
) -> Result<()> {
    use crate::algo::unwrap::Method;
    // The full cloud thinned evenly to the thesis's 220,000 points (every attribute kept with
    // its point, so the truth metrics still find each point's pixel).
    let full = pipeline::process(fs, &scanner.prepared, &params)?.cloud;
    let want = 220_000usize.min(full.len());
    let keep: Vec<usize> = (0..want).map(|i| i * full.len() / want).collect();
    let pick = |v: &Option<Vec<_>>| {
        v.as_ref()
            .map(|v: &Vec<_>| keep.iter().map(|&i| v[i]).collect())
    };
    let cloud = crate::types::PointCloud {
        points: keep.iter().map(|&i| full.points[i]).collect(),
        normals: pick(&full.normals),
        colors: None,
        origin: full
            .origin
            .as_ref()
            .map(|o| keep.iter().map(|&i| o[i]).collect()),
    };
    println!(
        "| method ({} points) | all pairs | local pairs | thesis Euclidean | unwrap + render ms (min) |",
        cloud.len()
    );
    println!("|---|---|---|---|---|");
    for method in [
        Method::Cylinder,
        Method::Equidistant,
        Method::Sphere,
        Method::Springs,
        Method::Hull,
        Method::Surface,
    ] {
        let mut u = cfg.file.unwrap;
        u.method = method;
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..repeat.clamp(1, 5) {
            let mut stages = Vec::new();
            let out = crate::app::unwrap_and_render(&cloud.points, &u, None, &mut stages)?;
            times.push(stage_ms(&stages, "unwrap") + stage_ms(&stages, "render"));
            last = Some(out);
        }
        let out = last.expect("at least one run");
        let mut rep = crate::app::UnwrapReport::empty(&out);
        scanner.measure_unwrap(&cloud, &out, &mut rep);
        let d = rep.distortion.expect("distortion measured");
        let name = serde_json::to_value(method)?;
        println!(
            "| {} | {:.2}% | {:.2}% | {:.2}% | {:.0} ({:.0}) |",
            name.as_str().unwrap_or("?"),
            d.all_pairs * 100.0,
            d.local_pairs * 100.0,
            d.euclidean_all_pairs * 100.0,
            median(times.clone()),
            min(&times)
        );
    }
    Ok(())
}

/// Capture end → print.png committed, as a scanner runs it: the frames are in memory (rendered
/// once beforehand), each run decodes, merges, checks, unwraps, renders and writes a scan folder
/// (no simulator metrics: the hardware path of [`crate::app::process_capture`]). Prints each
/// stage's median and the total's median and best.
fn latency(
    cfg: &Config,
    fs: &crate::types::FrameSet,
    prepared: &pipeline::Prepared,
    repeat: usize,
) -> Result<()> {
    let spool = std::env::temp_dir().join(format!("rollscan-bench-{}", std::process::id()));
    crate::output::create_private_dir(&spool)?;
    let processor = crate::app::Processor::Hardware(Box::new(pipeline::Prepared::new(
        &prepared.calibration,
        prepared.orientation,
    )));
    let (cfg, fs) = (
        std::sync::Arc::new(cfg.clone()),
        std::sync::Arc::new(fs.clone()),
    );
    let mut per_stage: Vec<(String, Vec<f64>)> = Vec::new();
    let (mut total, mut write, mut heap) = (Vec::new(), Vec::new(), 0usize);
    let mut cpu = Vec::new();
    for _ in 0..repeat {
        let base = heap_reset_peak();
        let c0 = process_cpu_ms();
        let t0 = Instant::now();
        let dir = crate::app::process_capture(&cfg, &processor, &fs, 0.0, &spool, false)?;
        let all = t0.elapsed().as_secs_f64() * 1e3;
        cpu.push(process_cpu_ms() - c0);
        total.push(all);
        heap = heap.max(heap_peak() - base);
        let report: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("report.json"))?)?;
        // What the stages do not time: the folder written and committed (and the hand-offs).
        let mut rest = all;
        for s in report["stages"].as_array().into_iter().flatten() {
            let (name, ms) = (
                s["stage"].as_str().unwrap_or("?").to_string(),
                s["wall_ms"].as_f64().unwrap_or(f64::NAN),
            );
            if name == "capture" {
                continue;
            }
            if !pipeline::StageTime::within_decode(&name) {
                rest -= ms;
            }
            match per_stage.iter_mut().find(|(n, _)| *n == name) {
                Some((_, v)) => v.push(ms),
                None => per_stage.push((name, vec![ms])),
            }
        }
        write.push(rest);
        std::fs::remove_dir_all(&dir)?;
    }
    let _ = std::fs::remove_dir_all(&spool);
    println!(
        "rollscan bench --latency — capture end → print.png committed, {} threads, median of {repeat} runs",
        rayon::current_num_threads()
    );
    println!();
    println!("| stage | median ms | best ms |");
    println!("|---|---|---|");
    for (name, v) in &per_stage {
        println!("| {name} | {:.1} | {:.1} |", median(v.clone()), min(v));
    }
    println!(
        "| write (the rest: folder written, fsynced, committed) | {:.1} | {:.1} |",
        median(write.clone()),
        min(&write)
    );
    println!(
        "| **total (capture end → folder committed)** | **{:.1}** | **{:.1}** |",
        median(total.clone()),
        min(&total)
    );
    println!(
        "| CPU time of the process over the total (user + system, all threads) | {:.1} | {:.1} |",
        median(cpu.clone()),
        min(&cpu)
    );
    println!();
    println!("heap peak above the frames: {:.1} MB", heap as f64 / MB);
    // Unwrap + render against point count: the scan's cloud thinned evenly.
    let full = pipeline::process(&fs, prepared, &cfg.process_params())?.cloud;
    println!();
    println!("| points | unwrap ms (best) | render ms (best) | total ms (best) | heap peak MB |");
    println!("|---|---|---|---|---|");
    for want in [55_000usize, 110_000, 220_000, 440_000, full.len()] {
        let want = want.min(full.len());
        let pts: Vec<[f32; 3]> = (0..want)
            .map(|i| full.points[i * full.len() / want])
            .collect();
        let (mut un, mut re, mut tot, mut hp) = (Vec::new(), Vec::new(), Vec::new(), 0);
        for _ in 0..repeat.min(5) {
            let base = heap_reset_peak();
            let mut stages = Vec::new();
            crate::app::unwrap_and_render(&pts, &cfg.file.unwrap, None, &mut stages)?;
            hp = hp.max(heap_peak() - base);
            let (u, r) = (stage_ms(&stages, "unwrap"), stage_ms(&stages, "render"));
            un.push(u);
            re.push(r);
            tot.push(u + r);
        }
        println!(
            "| {want} | {:.0} ({:.0}) | {:.0} ({:.0}) | {:.0} ({:.0}) | {:.1} |",
            median(un.clone()),
            min(&un),
            median(re.clone()),
            min(&re),
            median(tot.clone()),
            min(&tot),
            hp as f64 / MB
        );
    }
    if let Some(rss) = peak_rss() {
        println!(
            "peak resident set (simulator included): {:.1} MB",
            rss as f64 / MB
        );
    }
    Ok(())
}

/// Median and best of `repeat` timings of `f`, ms.
fn time_ms(repeat: usize, mut f: impl FnMut()) -> serde_json::Value {
    let v: Vec<f64> = (0..repeat.max(1))
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    serde_json::json!({"median_ms": median(v.clone()), "best_ms": min(&v)})
}

/// `rollscan bench --peers DIR`: rollscan's side of scripts/bench/peers.py, on the inputs the
/// script also gives the peers: one camera's decode on one thread, and the whole frame set's
/// decode and triangulation on every thread (DIR/set); kNN (k = `unwrap.knn.k`), normals and
/// the convex hull of DIR/cloud.ply's points. One JSON object on stdout.
pub fn peers(cfg: &Config, dir: &std::path::Path, repeat: usize) -> Result<()> {
    use crate::algo::{knn, normals};
    let set = crate::hw::replay::read_frameset(&dir.join("set"))
        .map_err(|e| anyhow::anyhow!("{}: {e}", dir.join("set").display()))?;
    let fs = set.frames;
    let prepared = pipeline::Prepared::new(&fs.calibration, fs.schedule.orientation);
    let params = cfg.process_params();
    let cam = fs.calibration.cameras.len() / 2;
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let mut err = None;
    let decode_one = time_ms(repeat, || {
        let r =
            one.install(|| pipeline::decode_camera(&fs, &prepared, cam, &params, &mut Vec::new()));
        if let Err(e) = r {
            err = Some(e);
        }
    });
    if let Some(e) = err {
        anyhow::bail!("decoding {}: {e}", dir.join("set").display());
    }
    let decode_all = time_ms(repeat, || {
        let _ = pipeline::decode_all(&fs, &prepared, &params);
    });
    let ply = dir.join("cloud.ply");
    let bytes = crate::limits::read_bounded(&ply, crate::limits::MAX_PLY_BYTES)
        .map_err(|e| anyhow::anyhow!("{}: {e}", ply.display()))?;
    let cloud =
        crate::ply::read_ply(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", ply.display()))?;
    let k = cfg.file.unwrap.knn;
    let nb = knn::find_neighbours(&cloud.points, &k)?;
    let knn_t = time_ms(repeat, || {
        let _ = knn::find_neighbours(&cloud.points, &k);
    });
    let normals_t = time_ms(repeat, || {
        let _ = normals::estimate_normals(&cloud.points, &nb, &normals::NormalParams::default());
    });
    let pts: Vec<Vec<f64>> = cloud
        .points
        .iter()
        .map(|p| p.iter().map(|&v| v as f64).collect())
        .collect();
    let mut hull_faces = 0;
    let hull_t = time_ms(repeat.min(3), || {
        if let Ok(h) = chull::ConvexHull::try_new(&pts, 1e-7, None) {
            hull_faces = h.vertices_indices().1.len() / 3;
        }
    });
    let out = serde_json::json!({
        "simd": crate::simd::detected().name(),
        "threads": rayon::current_num_threads(),
        "camera": fs.calibration.cameras[cam].id,
        "frames_per_camera": fs.frames[cam].len(),
        "decode_one_camera_1_thread": decode_one,
        "decode_triangulate_all_cameras": decode_all,
        "points": cloud.points.len(),
        "k": k.k,
        "knn": knn_t,
        "normals": normals_t,
        "hull": hull_t,
        "hull_faces": hull_faces,
    });
    println!("{out}");
    Ok(())
}
