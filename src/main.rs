//! The `rollscan` command line: parses flags, then dispatches to the jobs in `rollscan::app`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[global_allocator]
static ALLOC: rollscan::bench::CountingAlloc = rollscan::bench::CountingAlloc;

#[derive(Parser)]
#[command(
    name = "rollscan",
    version,
    about = "Touchless 3D fingerprint scanner software"
)]
struct Cli {
    /// Config file (TOML); without it the built-in simulated rig (config/sim.toml) is used.
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    /// More log output (-v info is the default; -vv debug).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    verbose: u8,
    /// Only errors.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    mode: Mode,
}

#[derive(Subcommand)]
enum Mode {
    /// Run one scan on the configured rig and write a scan folder into the spool.
    Scan {
        /// Seed of the simulated finger and noise (overrides sim.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Spool folder (overrides output.spool_dir).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Number of scans (successive captures of the rig, with fresh sensor noise), run through
        /// the two-stage pipeline.
        #[arg(long, default_value_t = 1)]
        count: u64,
        /// The finger the scan holds (right-thumb … right-little, left-thumb … left-little;
        /// overrides output.finger): report.json and every record carry it.
        #[arg(long)]
        finger: Option<rollscan::formats::finger::FingerPosition>,
    },
    /// Record one capture of the simulated rig, with ground truth, as a frame set folder; with
    /// --target, captures of the printed target for `calibrate` instead.
    Simulate {
        /// The folder to create (must not exist).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seed: Option<u64>,
        /// Render the `[calibrate] target` checkerboard at seeded poses (white light and the
        /// schedule along u and v at each) instead of the finger.
        #[arg(long)]
        target: bool,
        /// Number of target poses (with --target).
        #[arg(long, default_value_t = 12, requires = "target")]
        poses: usize,
    },
    /// Calibrate the projector and cameras from target captures (docs/calibration.md): writes
    /// calibration.toml, calibration.yml (OpenCV) and report.json into a new folder.
    Calibrate {
        /// The capture folder (captures.toml; `simulate --target` or `ctl calibrate-capture`).
        captures: PathBuf,
        /// The folder to create (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// Put the world frame where the projector has the pose it has in this calibration file
        /// (a previous calibration of the scanner); default: the projector's own frame.
        #[arg(long)]
        align: Option<PathBuf>,
    },
    /// Decode recorded frame sets into scan folders: any number of them (docs/batch.md).
    Replay {
        /// Frame set folders, or folders to search for them.
        dirs: Vec<PathBuf>,
        /// A file naming more frame set folders, one per line (# comments).
        #[arg(long)]
        list: Option<PathBuf>,
        /// Spool folder (overrides output.spool_dir).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the cloud (cloud.ply, report.json) without unwrapping it (as output.print =
        /// false).
        #[arg(long)]
        no_unwrap: bool,
        /// Go on past a failed set, recording its error (the default; for scripts that say so).
        #[arg(long, conflicts_with = "fail_fast")]
        keep_going: bool,
        /// Start no further set once one fails.
        #[arg(long)]
        fail_fast: bool,
        /// The summary's path prefix (PREFIX.jsonl and PREFIX.csv); a rerun with the same one
        /// skips the sets it records as done with the same config. Default for more than one
        /// set: SPOOL/replay-summary (SPOOL/replay-summary-K-of-N with --shard).
        #[arg(long)]
        summary: Option<PathBuf>,
        /// Only the sets of shard K of N (0 ≤ K < N): a stable split by path, for job arrays.
        #[arg(long)]
        shard: Option<rollscan::batch::Shard>,
        /// Sets processed at once (1–64).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Also redo the sets the summary records as failed.
        #[arg(long)]
        retry_failed: bool,
    },
    /// Merge replay summaries (of shards) into one, last record per set winning, and print its
    /// digest.
    MergeSummaries {
        /// The shards' PREFIX.jsonl files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// The merged summary's prefix (PREFIX.jsonl and PREFIX.csv are written).
        #[arg(long)]
        out: PathBuf,
    },
    /// Turn another system's frames and calibration into a rollscan frame set (docs/import.md).
    Import {
        /// The folder of frames (BMP, PNG, TIFF, PGM/PPM; 8- or 16-bit, gray or colour).
        src: PathBuf,
        /// OpenCV FileStorage calibration, YAML or XML (rig, stereoCalibrate or SLStudio layout).
        #[arg(long)]
        calibration: PathBuf,
        /// The pattern schedule: `N-step:P1,P2,…` (e.g. `3-step:1,16`) or `P1xN1,P2xN2,…`.
        #[arg(long)]
        schedule: String,
        /// Fringe orientation of the schedule.
        #[arg(long, value_enum, default_value = "vertical")]
        orientation: Orientation,
        /// Sign of the phase step between consecutive frames (+1 or -1).
        #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
        shift_sign: i32,
        /// Which files are a camera's frames: ID=GLOB, GLOB relative to SRC (e.g.
        /// `cam0=left/*.bmp`); repeatable. Default: `*` for one camera, `ID/*` for several.
        #[arg(long, value_parser = parse_frames_arg)]
        frames: Vec<(String, String)>,
        /// Capture order of the matched files.
        #[arg(long, value_enum, default_value = "natural")]
        sort: rollscan::import::frames::SortRule,
        /// How colour frames become gray.
        #[arg(long, value_enum, default_value = "luma")]
        gray: rollscan::import::frames::GrayRule,
        /// The camera's id, for a stereo or SLStudio calibration (which names none).
        #[arg(long, default_value = "camera")]
        camera_id: String,
        /// The frame set folder to create (must not exist).
        #[arg(long)]
        out: PathBuf,
    },
    /// Unwrap a PLY point cloud (any scanner's) into a folder with print.png and report.json.
    Unwrap {
        /// The cloud (ASCII or binary PLY, mm; normals optional).
        cloud: PathBuf,
        /// surface, hull, cylinder, equidistant, sphere or springs (overrides unwrap.method).
        #[arg(long)]
        method: Option<rollscan::algo::unwrap::Method>,
        /// Output folder's parent (overrides output.spool_dir).
        #[arg(long)]
        out: Option<PathBuf>,
        /// The finger the scan holds (right-thumb … right-little, left-thumb … left-little;
        /// overrides output.finger): report.json and every record carry it.
        #[arg(long)]
        finger: Option<rollscan::formats::finger::FingerPosition>,
    },
    /// Run the scanner service: scan on finger present or `rollscan ctl scan` until SIGTERM.
    Daemon {
        /// Control socket (overrides daemon.socket).
        #[arg(long)]
        socket: Option<PathBuf>,
    },
    /// Talk to a running daemon: status | scan | trigger | reload | inject FAULT… | clear.
    Ctl {
        /// Control socket (overrides daemon.socket).
        #[arg(long)]
        socket: Option<PathBuf>,
        /// The command and its arguments.
        #[arg(required = true, trailing_var_arg = true, allow_hyphen_values = true)]
        command: Vec<String>,
    },
    /// Convert between an 8-bit gray PNG and WSQ (FBI WSQ 3.1, docs/outputs.md): a WSQ input
    /// is decoded to PNG, anything else encoded to WSQ.
    Wsq {
        /// The image to convert.
        input: PathBuf,
        /// The file to write (replaced atomically).
        #[arg(long)]
        out: PathBuf,
        /// Bits per pixel when encoding (0.75 ≈ 15:1, the FBI's rate for 500 ppi prints).
        #[arg(long, default_value_t = rollscan::formats::wsq::DEFAULT_BITRATE)]
        bitrate: f32,
        /// Resolution recorded when encoding, when the PNG does not carry one (1 … 10 000 ppi).
        #[arg(long, default_value_t = 500)]
        ppi: u32,
    },
    /// Time decode and triangulation on the simulated rig and report peak memory.
    Bench {
        /// Repetitions of each timed run (the median is reported).
        #[arg(long, default_value_t = 7)]
        repeat: usize,
        /// Time only what a scanner runs after the last frame (decode … print.png committed),
        /// stage by stage, with no simulator metrics; skips the other tables.
        #[arg(long)]
        latency: bool,
        /// Time rollscan on a peer benchmark's inputs (scripts/bench/peers.py): DIR/set (a
        /// frame set) and DIR/cloud.ply; prints one JSON object of medians and bests.
        #[arg(long, value_name = "DIR")]
        peers: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Orientation {
    Vertical,
    Horizontal,
}

fn parse_frames_arg(s: &str) -> Result<(String, String), String> {
    s.split_once('=')
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .filter(|(a, b)| !a.is_empty() && !b.is_empty())
        .ok_or_else(|| format!("{s:?} is not ID=GLOB"))
}

/// Exit status when every job ran but some cloud was refused as not a finger (its folder holds
/// cloud.ply and a report saying why); 1 is a failure, 2 a usage error (clap).
const EXIT_NOT_A_FINGER: u8 = 3;

fn main() -> ExitCode {
    // First, before any thread exists (docs/benchmarks.md: a scan's buffers reused, not
    // re-faulted).
    let retained = rollscan::heap::retain_freed_memory();
    let cli = Cli::parse();
    let level = match (cli.quiet, cli.verbose) {
        (true, _) => tracing::Level::ERROR,
        (false, 0 | 1) => tracing::Level::INFO,
        _ => tracing::Level::DEBUG,
    };
    tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    tracing::debug!("freed heap memory retained for reuse: {retained}");
    let code = match run(cli) {
        Ok(code) => code,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    };
    // For the tests' memory bounds: this process's own peak resident set (VmHWM).
    if std::env::var_os("ROLLSCAN_REPORT_PEAK_RSS").is_some()
        && let Some(kib) = std::fs::read_to_string("/proc/self/status")
            .ok()
            .and_then(|s| {
                s.lines().find_map(|l| {
                    l.strip_prefix("VmHWM:")?
                        .trim()
                        .strip_suffix("kB")?
                        .trim()
                        .parse::<u64>()
                        .ok()
                })
            })
    {
        eprintln!("rollscan peak RSS: {kib} KiB");
    }
    code
}

fn run(cli: Cli) -> Result<ExitCode> {
    let mut cfg = rollscan::config::Config::load(cli.config.as_deref())?;
    if let Mode::Scan {
        finger: Some(f), ..
    }
    | Mode::Unwrap {
        finger: Some(f), ..
    } = &cli.mode
    {
        cfg.file.output.finger = *f;
    }
    match cli.mode {
        Mode::Scan {
            seed, out, count, ..
        } => {
            if count == 1 {
                let w = rollscan::app::scan(&cfg, seed, out.as_deref())?;
                println!("{}", w.dir.display());
                if w.refused {
                    return Ok(ExitCode::from(EXIT_NOT_A_FINGER));
                }
            } else {
                let (dirs, failed) = rollscan::app::scan_many(&cfg, seed, out.as_deref(), count)?;
                for d in &dirs {
                    println!("{}", d.display());
                }
                if failed > 0 {
                    tracing::error!("{failed} of {count} scans failed");
                    return Ok(ExitCode::FAILURE);
                }
            }
        }
        Mode::Simulate {
            out,
            seed,
            target,
            poses,
        } => {
            let dir = if target {
                let seed = seed.unwrap_or(cfg.file.sim.seed);
                rollscan::calibration::simulate_captures(&cfg, poses, seed, &out)?
            } else {
                rollscan::app::simulate(&cfg, seed, &out)?
            };
            println!("{}", dir.display());
        }
        Mode::Calibrate {
            captures,
            out,
            align,
        } => {
            use rollscan::calibration::{WorldFrame, calibrate, write_outcome};
            let frame = match align {
                Some(p) => {
                    WorldFrame::AlignedTo(Box::new(rollscan::hw::rig::read_calibration(&p)?))
                }
                None => WorldFrame::Projector,
            };
            let o = calibrate(&captures, &cfg.file.calibrate, &cfg.file.decode, &frame)?;
            let r = &o.report;
            tracing::info!(
                "projector {}: RMS {:.3} px; cameras: {}",
                r["projector"]["id"],
                r["projector"]["rms_px"].as_f64().unwrap_or(f64::NAN),
                r["cameras"]
                    .as_array()
                    .map(|c| c
                        .iter()
                        .map(|c| format!(
                            "{} {:.3} px",
                            c["id"].as_str().unwrap_or("?"),
                            c["rms_px"].as_f64().unwrap_or(f64::NAN)
                        ))
                        .collect::<Vec<_>>()
                        .join(", "))
                    .unwrap_or_default()
            );
            let dir = write_outcome(&out, &o)?;
            println!("{}", dir.display());
        }
        Mode::Replay {
            dirs,
            list,
            out,
            no_unwrap,
            keep_going: _,
            fail_fast,
            summary,
            shard,
            jobs,
            retry_failed,
        } => {
            use rollscan::batch;
            if dirs.is_empty() && list.is_none() {
                anyhow::bail!(
                    "replay: name frame set folders, folders holding them, or --list FILE"
                );
            }
            if !(1..=batch::MAX_JOBS).contains(&jobs) {
                anyhow::bail!("--jobs: 1 to {}, not {jobs}", batch::MAX_JOBS);
            }
            let spool = out.unwrap_or_else(|| cfg.file.output.spool_dir.clone());
            let sets = batch::find_sets(&dirs, list.as_deref())?;
            let summary = summary.or_else(|| {
                (sets.len() > 1).then(|| match shard {
                    Some(s) => spool.join(format!("replay-summary-{}-of-{}", s.index, s.count)),
                    None => spool.join("replay-summary"),
                })
            });
            let opts = batch::Options {
                spool,
                print: !no_unwrap,
                keep_going: !fail_fast,
                summary,
                shard,
                jobs,
                retry_failed,
                bar: std::io::IsTerminal::is_terminal(&std::io::stderr()),
                log_every: std::time::Duration::from_secs(10),
                quiet: cli.quiet,
            };
            let o = batch::run(&cfg, &sets, &opts)?;
            let failed = o.records.iter().filter(|r| r.status == "failed").count();
            let refused = o
                .records
                .iter()
                .filter(|r| r.status == "not_a_finger")
                .count();
            if failed > 0 {
                tracing::error!("{failed} of {} frame sets failed", o.records.len());
                return Ok(ExitCode::FAILURE);
            }
            if refused > 0 {
                return Ok(ExitCode::from(EXIT_NOT_A_FINGER));
            }
        }
        Mode::MergeSummaries { files, out } => {
            use rollscan::batch;
            let all = batch::merge(&files)?;
            batch::write_summary(&out, &all)?;
            eprint!("{}", batch::digest(&all, 0, std::time::Duration::ZERO));
            println!("{}", batch::summary_paths(&out).0.display());
        }
        Mode::Import {
            src,
            calibration,
            schedule,
            orientation,
            shift_sign,
            frames,
            sort,
            gray,
            camera_id,
            out,
        } => {
            use rollscan::algo::phase::FringeOrientation;
            let orientation = match orientation {
                Orientation::Vertical => FringeOrientation::Vertical,
                Orientation::Horizontal => FringeOrientation::Horizontal,
            };
            let schedule = rollscan::import::parse_schedule(&schedule, orientation, shift_sign)
                .map_err(|e| anyhow::anyhow!("--schedule: {e}"))?;
            let opts = rollscan::import::ImportOptions {
                src,
                calibration,
                schedule,
                frames,
                sort,
                gray,
                camera_id,
            };
            let dir = rollscan::import::import(&opts, &out)?;
            println!("{}", dir.display());
        }
        Mode::Unwrap {
            cloud, method, out, ..
        } => {
            let spool = out.unwrap_or_else(|| cfg.file.output.spool_dir.clone());
            let w = rollscan::app::unwrap_ply(&cfg, &cloud, method, &spool)?;
            println!("{}", w.dir.display());
            if w.refused {
                tracing::error!(
                    "{}: not a finger, no print (the reason is in {})",
                    cloud.display(),
                    w.dir.join("report.json").display()
                );
                return Ok(ExitCode::from(EXIT_NOT_A_FINGER));
            }
        }
        Mode::Daemon { socket } => rollscan::daemon::run(cfg, cli.config.clone(), socket)?,
        Mode::Ctl { socket, command } => {
            let socket = socket.unwrap_or_else(|| cfg.file.daemon.socket.clone());
            if !rollscan::daemon::ctl(&socket, &command)? {
                return Ok(ExitCode::FAILURE);
            }
        }
        Mode::Bench {
            repeat,
            latency,
            peers,
        } => match peers {
            Some(dir) => rollscan::bench::peers(&cfg, &dir, repeat)?,
            None => rollscan::bench::run(&cfg, repeat, latency)?,
        },
        Mode::Wsq {
            input,
            out,
            bitrate,
            ppi,
        } => rollscan::formats::convert_wsq(&input, &out, bitrate, ppi)?,
    }
    Ok(ExitCode::SUCCESS)
}
