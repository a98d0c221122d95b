//! `rollscan replay` over many frame sets (docs/batch.md): finding the sets, sharding them, a
//! resumable summary written as the run goes (JSON lines and CSV), progress on a terminal or as
//! log lines, concurrent sets, and the digest at the end.

use crate::config::Config;
use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// Deepest a parent folder is searched for frame sets.
pub const MAX_DEPTH: usize = 8;
/// Most sets one run takes.
pub const MAX_SETS: usize = 10_000_000;
/// Most concurrent sets (`--jobs`).
pub const MAX_JOBS: usize = 64;
/// Largest shard count (`--shard K/N`).
pub const MAX_SHARDS: u32 = 100_000;
/// Longest summary line read back (a longer one is a damaged summary).
pub const MAX_RECORD_BYTES: usize = 64 * 1024;

/// FNV-1a, 64 bit: a stable content hash (not a defence against adversarial input; used to
/// recognise a set or config already processed and to pick shards).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// One shard of `count`: sets whose path hashes to `index` modulo `count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> Result<Shard, String> {
        let (k, n) = s
            .split_once('/')
            .ok_or_else(|| format!("{s:?} is not K/N (e.g. 0/4)"))?;
        let (index, count): (u32, u32) = (
            k.parse().map_err(|_| format!("{k:?} is not a number"))?,
            n.parse().map_err(|_| format!("{n:?} is not a number"))?,
        );
        if count == 0 || count > MAX_SHARDS || index >= count {
            return Err(format!(
                "{s}: needs 0 ≤ K < N ≤ {MAX_SHARDS} (Slurm: $SLURM_ARRAY_TASK_ID/N with \
                 --array=0-(N-1))"
            ));
        }
        Ok(Shard { index, count })
    }
}

impl Shard {
    pub fn holds(&self, set: &str) -> bool {
        fnv1a(set.as_bytes()) % self.count as u64 == self.index as u64
    }
}

/// The frame sets named by `inputs` (each a frame set folder, or a folder searched for them up
/// to [`MAX_DEPTH`] levels, sorted by path) and by the lines of `list` (one folder per line;
/// blank lines and `#` comments skipped), in that order, each once.
pub fn find_sets(inputs: &[PathBuf], list: Option<&Path>) -> Result<Vec<PathBuf>> {
    let mut named: Vec<PathBuf> = inputs.to_vec();
    if let Some(l) = list {
        let bytes = crate::limits::read_bounded(l, crate::limits::MAX_TEXT_FILE_BYTES)
            .map_err(|e| anyhow!("--list {}: {e}", l.display()))?;
        let text = String::from_utf8(bytes)
            .map_err(|_| anyhow!("--list {}: not UTF-8 text", l.display()))?;
        named.extend(
            text.lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .map(PathBuf::from),
        );
    }
    let mut sets = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for p in &named {
        let before = sets.len();
        search(p, 0, &mut sets)?;
        if sets.len() == before {
            let m = p.join(crate::hw::replay::MANIFEST);
            let why = match std::fs::metadata(&m) {
                Err(e) => format!("cannot read ({e})"),
                Ok(_) => "not a file".into(),
            };
            bail!(
                "{}: {why}, and no folder under {} holds a frame set",
                m.display(),
                p.display()
            );
        }
        if sets.len() > MAX_SETS {
            bail!("more than {MAX_SETS} frame sets");
        }
    }
    sets.retain(|s: &PathBuf| seen.insert(s.clone()));
    Ok(sets)
}

fn search(p: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    if p.join(crate::hw::replay::MANIFEST).is_file() {
        out.push(p.to_path_buf());
        return Ok(());
    }
    let meta = std::fs::symlink_metadata(p).with_context(|| format!("{}", p.display()))?;
    if !meta.is_dir() || depth >= MAX_DEPTH {
        return Ok(());
    }
    let mut children: Vec<PathBuf> = std::fs::read_dir(p)
        .with_context(|| format!("{}: cannot list", p.display()))?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_type().is_ok_and(|t| t.is_dir()))
        .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
        .map(|e| e.path())
        .collect();
    children.sort();
    for c in children {
        search(&c, depth + 1, out)?;
    }
    Ok(())
}

/// One set's line of the summary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Record {
    /// The set's folder, as found.
    pub set: String,
    /// Hash of the config and the set's manifest: a rerun skips a set whose key is unchanged.
    pub key: String,
    /// "ok", "not_a_finger" or "failed".
    pub status: String,
    pub scan_folder: Option<String>,
    pub error: Option<String>,
    /// The error's root cause with paths left out: what failures are grouped by.
    pub cause: Option<String>,
    pub wall_ms: f64,
    /// Stage wall times, ms (the scan report's).
    pub stages: Vec<(String, f64)>,
    /// Metrics against the set's truth, where it has some.
    pub metrics: Metrics,
}

/// The truth metrics a summary keeps (docs/algorithms.md has their meaning).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub decoded_fraction: Option<f64>,
    pub proj_coord_rms_px: Option<f64>,
    pub depth_rms_um: Option<f64>,
    pub fringe_order_errors: Option<f64>,
    pub print_ncc: Option<f64>,
    pub distortion_all_pairs: Option<f64>,
    pub distortion_local_pairs: Option<f64>,
}

impl Metrics {
    fn of_report(r: &serde_json::Value) -> Metrics {
        let f = |v: &serde_json::Value| v.as_f64();
        let d = &r["decode"]["all"];
        let u = &r["unwrap"];
        Metrics {
            decoded_fraction: f(&d["decoded_fraction"]),
            proj_coord_rms_px: f(&d["proj_coord_rms_px"]),
            depth_rms_um: f(&d["depth_rms_um"]),
            fringe_order_errors: f(&d["fringe_order_errors"]),
            print_ncc: f(&u["print_ncc"]),
            distortion_all_pairs: f(&u["distortion"]["all_pairs"]),
            distortion_local_pairs: f(&u["distortion"]["local_pairs"]),
        }
    }

    fn named(&self) -> [(&'static str, Option<f64>); 7] {
        [
            ("decoded_fraction", self.decoded_fraction),
            ("proj_coord_rms_px", self.proj_coord_rms_px),
            ("depth_rms_um", self.depth_rms_um),
            ("fringe_order_errors", self.fringe_order_errors),
            ("print_ncc", self.print_ncc),
            ("distortion_all_pairs", self.distortion_all_pairs),
            ("distortion_local_pairs", self.distortion_local_pairs),
        ]
    }
}

const CSV_HEADER: &str = "set,status,scan_folder,error,wall_ms,stages,decoded_fraction,\
                          proj_coord_rms_px,depth_rms_um,fringe_order_errors,print_ncc,\
                          distortion_all_pairs,distortion_local_pairs";

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", s.replace('"', "\"\"").replace(['\n', '\r'], " "))
    } else {
        s.to_string()
    }
}

impl Record {
    pub fn csv_row(&self) -> String {
        let opt = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x}"));
        let stages = self
            .stages
            .iter()
            .map(|(n, ms)| format!("{n}={ms:.1}"))
            .collect::<Vec<_>>()
            .join(";");
        let mut cols = vec![
            csv_field(&self.set),
            self.status.clone(),
            csv_field(self.scan_folder.as_deref().unwrap_or("")),
            csv_field(self.error.as_deref().unwrap_or("")),
            format!("{:.1}", self.wall_ms),
            csv_field(&stages),
        ];
        cols.extend(self.metrics.named().iter().map(|(_, v)| opt(*v)));
        cols.join(",")
    }
}

/// The summary files of a run: `PREFIX.jsonl` (the record of truth, appended and synced line by
/// line) and `PREFIX.csv` (the same rows for spreadsheets).
pub struct Summary {
    jsonl: std::fs::File,
    csv: std::fs::File,
    pub path: PathBuf,
}

/// `PREFIX.jsonl` and `PREFIX.csv`.
pub fn summary_paths(prefix: &Path) -> (PathBuf, PathBuf) {
    let s = prefix.as_os_str().to_string_lossy();
    (
        PathBuf::from(format!("{s}.jsonl")),
        PathBuf::from(format!("{s}.csv")),
    )
}

/// Reads a summary's records (the last per set wins); a torn last line — a run killed mid-write
/// — is ignored, any other bad line is an error naming the file and line.
pub fn read_records(path: &Path) -> Result<Vec<Record>> {
    let f =
        std::fs::File::open(path).with_context(|| format!("{}: cannot open", path.display()))?;
    let mut lines = Vec::new();
    let mut reader = std::io::BufReader::new(f);
    loop {
        let mut buf = Vec::new();
        let n = std::io::Read::take(&mut reader, MAX_RECORD_BYTES as u64 + 1)
            .read_until(b'\n', &mut buf)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        if n == 0 {
            break;
        }
        if buf.len() > MAX_RECORD_BYTES {
            bail!(
                "{}: line {}: longer than {MAX_RECORD_BYTES} bytes",
                path.display(),
                lines.len() + 1
            );
        }
        lines.push(buf);
    }
    let mut out: Vec<Record> = Vec::new();
    let mut at: HashMap<String, usize> = HashMap::new();
    let last = lines.len();
    for (i, l) in lines.iter().enumerate() {
        let torn = i + 1 == last && !l.ends_with(b"\n");
        match serde_json::from_slice::<Record>(l) {
            Ok(r) => match at.get(&r.set) {
                Some(&k) => out[k] = r,
                None => {
                    at.insert(r.set.clone(), out.len());
                    out.push(r);
                }
            },
            Err(_) if torn => {}
            Err(e) => bail!("{}: line {}: {e}", path.display(), i + 1),
        }
    }
    Ok(out)
}

impl Summary {
    /// Opens (appending) or creates the summary at `prefix`.
    pub fn open(prefix: &Path) -> Result<Summary> {
        let (j, c) = summary_paths(prefix);
        if let Some(d) = j.parent().filter(|d| !d.as_os_str().is_empty()) {
            crate::output::create_private_dir(d)
                .with_context(|| format!("{}: cannot create", d.display()))?;
        }
        let open = |p: &Path| {
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .with_context(|| format!("{}: cannot open for appending", p.display()))
        };
        let jsonl = open(&j)?;
        drop_torn_tail(&j)?;
        let mut csv = open(&c)?;
        drop_torn_tail(&c)?;
        if csv.metadata()?.len() == 0 {
            writeln!(csv, "{CSV_HEADER}")?;
        }
        Ok(Summary {
            jsonl,
            csv,
            path: j,
        })
    }

    /// Appends one record to both files and syncs them.
    pub fn append(&mut self, r: &Record) -> Result<()> {
        let mut line = serde_json::to_vec(r)?;
        line.push(b'\n');
        self.jsonl.write_all(&line)?;
        self.jsonl.sync_data()?;
        writeln!(self.csv, "{}", r.csv_row())?;
        self.csv.sync_data()?;
        Ok(())
    }
}

/// Cuts a file after its last newline: the half line a run killed mid-write left (its set was
/// not recorded, so the rerun does it again).
fn drop_torn_tail(path: &Path) -> Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(path)
        .with_context(|| format!("{}: cannot open", path.display()))?;
    let len = f.metadata()?.len();
    let mut end = len;
    let mut buf = vec![0u8; 4096];
    while end > 0 {
        let start = end.saturating_sub(buf.len() as u64);
        f.seek(SeekFrom::Start(start))?;
        let chunk = &mut buf[..(end - start) as usize];
        f.read_exact(chunk)?;
        if let Some(i) = chunk.iter().rposition(|&b| b == b'\n') {
            end = start + i as u64 + 1;
            break;
        }
        end = start;
    }
    if end < len {
        tracing::warn!("{}: dropped a torn last line", path.display());
        f.set_len(end)?;
    }
    Ok(())
}

/// Writes `records` (sorted by set) as a fresh summary at `prefix`, atomically.
pub fn write_summary(prefix: &Path, records: &[Record]) -> Result<()> {
    let mut rs = records.to_vec();
    rs.sort_by(|a, b| a.set.cmp(&b.set));
    let (j, c) = summary_paths(prefix);
    let mut jl = Vec::new();
    let mut cs = format!("{CSV_HEADER}\n").into_bytes();
    for r in &rs {
        jl.extend(serde_json::to_vec(r)?);
        jl.push(b'\n');
        cs.extend(r.csv_row().bytes());
        cs.push(b'\n');
    }
    crate::output::write_atomic(&j, &jl).with_context(|| format!("{}", j.display()))?;
    crate::output::write_atomic(&c, &cs).with_context(|| format!("{}", c.display()))?;
    Ok(())
}

/// What an error is grouped by in the digest: its root cause, with paths replaced by `…`.
pub fn cause_of(e: &anyhow::Error) -> String {
    let root = e.root_cause().to_string();
    let text = if root.len() < 8 {
        format!("{e:#}")
    } else {
        root
    };
    text.split_whitespace()
        .map(|w| if w.contains('/') { "…" } else { w })
        .collect::<Vec<_>>()
        .join(" ")
        .chars()
        .take(120)
        .collect()
}

/// Options of a batch replay.
pub struct Options {
    pub spool: PathBuf,
    pub print: bool,
    /// Go on past a failed set (else no new set starts after one fails).
    pub keep_going: bool,
    pub summary: Option<PathBuf>,
    pub shard: Option<Shard>,
    pub jobs: usize,
    pub retry_failed: bool,
    /// Draw a progress bar (a terminal), else log a line every `log_every`.
    pub bar: bool,
    pub log_every: Duration,
    pub quiet: bool,
}

/// The run's totals.
#[derive(Debug, Default)]
pub struct Outcome {
    pub ok: usize,
    pub refused: usize,
    pub failed: usize,
    pub skipped: usize,
    pub records: Vec<Record>,
}

enum Progress {
    Bar(indicatif::ProgressBar),
    Lines { last: Instant, every: Duration },
    Quiet,
}

impl Progress {
    fn info(&self, msg: &str) {
        match self {
            Progress::Bar(b) => b.println(msg),
            _ => tracing::info!("{msg}"),
        }
    }

    fn note(&self, msg: &str) {
        match self {
            Progress::Bar(b) => b.println(msg),
            Progress::Lines { .. } | Progress::Quiet => tracing::error!("{msg}"),
        }
    }
}

/// The config's part of a set's key (what changes the output: the file and `print`).
pub fn config_hash(cfg: &Config, print: bool) -> u64 {
    let text = toml::to_string(&cfg.file).unwrap_or_default();
    fnv1a(format!("{text}\nprint={print}").as_bytes())
}

fn manifest_hash(set: &Path) -> Result<u64> {
    let m = set.join(crate::hw::replay::MANIFEST);
    let bytes = crate::limits::read_bounded(&m, crate::limits::MAX_TEXT_FILE_BYTES)
        .map_err(|e| anyhow!("{}: {e}", m.display()))?;
    Ok(fnv1a(&bytes))
}

/// Replays `sets` (already found) into `opts.spool` with the summary, progress and digest.
pub fn run(cfg: &Config, sets: &[PathBuf], opts: &Options) -> Result<Outcome> {
    let jobs = opts.jobs.clamp(1, MAX_JOBS);
    let chosen: Vec<&PathBuf> = sets
        .iter()
        .filter(|s| opts.shard.is_none_or(|sh| sh.holds(&s.to_string_lossy())))
        .collect();
    let cfg_hash = config_hash(cfg, opts.print);
    let done: HashMap<String, Record> = match &opts.summary {
        Some(p) if summary_paths(p).0.exists() => read_records(&summary_paths(p).0)?
            .into_iter()
            .map(|r| (r.set.clone(), r))
            .collect(),
        _ => HashMap::new(),
    };
    let mut summary = opts.summary.as_deref().map(Summary::open).transpose()?;
    let mut out = Outcome::default();
    let mut todo: Vec<(PathBuf, String)> = Vec::new();
    for s in chosen {
        let name = s.to_string_lossy().to_string();
        let key = match manifest_hash(s) {
            Ok(h) => format!("{cfg_hash:016x}-{h:016x}"),
            Err(_) => format!("{cfg_hash:016x}-unreadable"),
        };
        match done.get(&name) {
            Some(r) if r.key == key && (r.status != "failed" || !opts.retry_failed) => {
                out.skipped += 1;
                out.records.push(r.clone());
            }
            _ => todo.push((s.clone(), key)),
        }
    }
    let total = todo.len();
    let progress = if opts.quiet || total < 2 {
        Progress::Quiet
    } else if opts.bar {
        let b = indicatif::ProgressBar::new(total as u64);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {pos}/{len} sets · {msg} · ETA {eta}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
            .progress_chars("=> "),
        );
        b.enable_steady_tick(Duration::from_millis(200));
        Progress::Bar(b)
    } else {
        Progress::Lines {
            last: Instant::now(),
            every: opts.log_every,
        }
    };
    if out.skipped > 0 && !opts.quiet {
        progress.info(&format!(
            "replay: {} set(s) already done with this config, skipped",
            out.skipped
        ));
    }
    let t0 = Instant::now();
    let (job_tx, job_rx) = crossbeam_channel::bounded::<(PathBuf, String)>(jobs);
    let (res_tx, res_rx) = crossbeam_channel::unbounded::<Record>();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let mut progress = progress;
    std::thread::scope(|scope| -> Result<()> {
        let stop = &stop;
        for _ in 0..jobs {
            let (rx, tx) = (job_rx.clone(), res_tx.clone());
            scope.spawn(move || {
                for (set, key) in rx {
                    // After a failure under --fail-fast, queued sets are dropped unrecorded
                    // (a rerun does them).
                    if stop.load(std::sync::atomic::Ordering::SeqCst) {
                        continue;
                    }
                    let r = replay_record(cfg, &set, key, &opts.spool, opts.print);
                    if r.status == "failed" && !opts.keep_going {
                        stop.store(true, std::sync::atomic::Ordering::SeqCst);
                    }
                    let _ = tx.send(r);
                }
            });
        }
        drop(res_tx);
        let feeder = scope.spawn(move || {
            for t in todo {
                if stop.load(std::sync::atomic::Ordering::SeqCst) {
                    break;
                }
                if job_tx.send(t).is_err() {
                    break;
                }
            }
            drop(job_tx);
        });
        let mut n = 0usize;
        for r in res_rx {
            n += 1;
            match r.status.as_str() {
                "ok" => out.ok += 1,
                "not_a_finger" => {
                    out.refused += 1;
                    progress.note(&format!("{}: not a finger, no print", r.set));
                }
                _ => {
                    out.failed += 1;
                    progress.note(&format!(
                        "{}: {}",
                        r.set,
                        r.error.as_deref().unwrap_or("failed")
                    ));
                    if !opts.keep_going {
                        stop.store(true, std::sync::atomic::Ordering::SeqCst);
                    }
                }
            }
            if let Some(dir) = &r.scan_folder
                && r.status != "failed"
            {
                println!("{dir}");
            }
            if let Some(s) = summary.as_mut() {
                s.append(&r)?;
            }
            let msg = format!(
                "{} ok, {} not a finger, {} failed",
                out.ok, out.refused, out.failed
            );
            match &mut progress {
                Progress::Bar(b) => {
                    b.set_message(msg);
                    b.inc(1);
                }
                Progress::Lines { last, every } => {
                    if last.elapsed() >= *every || n == total {
                        let rate = n as f64 / t0.elapsed().as_secs_f64().max(1e-3) * 3600.0;
                        tracing::info!("replay: {n}/{total} sets ({msg}), {rate:.0} sets/h");
                        *last = Instant::now();
                    }
                }
                Progress::Quiet => {}
            }
            out.records.push(r);
        }
        let _ = feeder.join();
        Ok(())
    })?;
    if let Progress::Bar(b) = &progress {
        b.finish_and_clear();
    }
    if !opts.quiet && out.records.len() > 1 {
        eprint!("{}", digest(&out.records, out.skipped, t0.elapsed()));
    }
    Ok(out)
}

/// Replays one set into a record (never an error: a failure is the record's status).
fn replay_record(cfg: &Config, set: &Path, key: String, spool: &Path, print: bool) -> Record {
    let t0 = Instant::now();
    let name = set.to_string_lossy().to_string();
    match crate::app::replay_one(cfg, set, spool, print) {
        Ok(w) => {
            let report: serde_json::Value = std::fs::read(w.dir.join("report.json"))
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok())
                .unwrap_or_default();
            let stages = report["stages"]
                .as_array()
                .map(|a| {
                    a.iter()
                        .filter_map(|s| {
                            Some((s["stage"].as_str()?.to_string(), s["wall_ms"].as_f64()?))
                        })
                        .collect()
                })
                .unwrap_or_default();
            Record {
                set: name,
                key,
                status: if w.refused { "not_a_finger" } else { "ok" }.into(),
                scan_folder: Some(w.dir.to_string_lossy().to_string()),
                error: None,
                cause: None,
                wall_ms: t0.elapsed().as_secs_f64() * 1e3,
                stages,
                metrics: Metrics::of_report(&report),
            }
        }
        Err(e) => Record {
            set: name,
            key,
            status: "failed".into(),
            scan_folder: None,
            error: Some(format!("{e:#}")),
            cause: Some(cause_of(&e)),
            wall_ms: t0.elapsed().as_secs_f64() * 1e3,
            stages: Vec::new(),
            metrics: Metrics::default(),
        },
    }
}

/// The one-screen digest: counts, failures by cause, metric distributions, throughput.
pub fn digest(records: &[Record], skipped: usize, wall: Duration) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let count = |st: &str| records.iter().filter(|r| r.status == st).count();
    let _ = writeln!(
        s,
        "replay: {} sets: {} ok, {} not a finger, {} failed ({} skipped as already done)",
        records.len(),
        count("ok"),
        count("not_a_finger"),
        count("failed"),
        skipped
    );
    let mut causes: Vec<(String, usize)> = Vec::new();
    for r in records.iter().filter(|r| r.status == "failed") {
        let c = r.cause.clone().unwrap_or_default();
        match causes.iter_mut().find(|(k, _)| *k == c) {
            Some((_, n)) => *n += 1,
            None => causes.push((c, 1)),
        }
    }
    causes.sort_by_key(|c| std::cmp::Reverse(c.1));
    if !causes.is_empty() {
        let _ = writeln!(s, "failures by cause:");
        for (c, n) in causes.iter().take(8) {
            let _ = writeln!(s, "  {n:>6}  {c}");
        }
    }
    let names = Metrics::default().named().map(|(n, _)| n);
    let mut wrote_header = false;
    for (i, name) in names.iter().enumerate() {
        let mut v: Vec<f64> = records
            .iter()
            .filter_map(|r| r.metrics.named()[i].1)
            .filter(|x| x.is_finite())
            .collect();
        if v.is_empty() {
            continue;
        }
        if !wrote_header {
            let _ = writeln!(s, "metrics (sets with truth): min / median / max");
            wrote_header = true;
        }
        v.sort_by(f64::total_cmp);
        let _ = writeln!(
            s,
            "  {name:<24} {:.4} / {:.4} / {:.4}  ({} sets)",
            v[0],
            v[v.len() / 2],
            v[v.len() - 1],
            v.len()
        );
    }
    let ran = records.len().saturating_sub(skipped);
    if ran > 0 && wall.as_secs_f64() > 0.0 {
        let _ = writeln!(
            s,
            "throughput: {ran} sets in {:.1} s, {:.0} sets/h",
            wall.as_secs_f64(),
            ran as f64 / wall.as_secs_f64() * 3600.0
        );
    }
    s
}

/// The records of several summaries (shards), the last record per set winning.
pub fn merge(files: &[PathBuf]) -> Result<Vec<Record>> {
    let mut all: Vec<Record> = Vec::new();
    let mut at: HashMap<String, usize> = HashMap::new();
    for f in files {
        for r in read_records(f)? {
            match at.get(&r.set) {
                Some(&k) => all[k] = r,
                None => {
                    at.insert(r.set.clone(), all.len());
                    all.push(r);
                }
            }
        }
    }
    Ok(all)
}
