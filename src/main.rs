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
    },
    /// Record one capture of the simulated rig, with ground truth, as a frame set folder.
    Simulate {
        /// The frame set folder to create (must not exist).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Decode recorded frame sets into scan folders.
    Replay {
        /// Frame set folders.
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Spool folder (overrides output.spool_dir).
        #[arg(long)]
        out: Option<PathBuf>,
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
    /// Time decode and triangulation on the simulated rig and report peak memory.
    Bench {
        /// Repetitions of each timed run (the median is reported).
        #[arg(long, default_value_t = 7)]
        repeat: usize,
    },
}

fn main() -> ExitCode {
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
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            tracing::error!("{e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    let cfg = rollscan::config::Config::load(cli.config.as_deref())?;
    match cli.mode {
        Mode::Scan { seed, out, count } => {
            if count == 1 {
                let dir = rollscan::app::scan(&cfg, seed, out.as_deref())?;
                println!("{}", dir.display());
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
        Mode::Simulate { out, seed } => {
            let dir = rollscan::app::simulate(&cfg, seed, &out)?;
            println!("{}", dir.display());
        }
        Mode::Replay { dirs, out } => {
            let spool = out.unwrap_or_else(|| cfg.file.output.spool_dir.clone());
            let mut failed = 0;
            for d in &dirs {
                match rollscan::app::replay_one(&cfg, d, &spool) {
                    Ok(p) => println!("{}", p.display()),
                    Err(e) => {
                        tracing::error!("{}: {e:#}", d.display());
                        failed += 1;
                    }
                }
            }
            if failed > 0 {
                tracing::error!("{failed} of {} frame sets failed", dirs.len());
                return Ok(ExitCode::FAILURE);
            }
        }
        Mode::Unwrap { cloud, method, out } => {
            let spool = out.unwrap_or_else(|| cfg.file.output.spool_dir.clone());
            let dir = rollscan::app::unwrap_ply(&cfg, &cloud, method, &spool)?;
            println!("{}", dir.display());
        }
        Mode::Daemon { socket } => rollscan::daemon::run(cfg, cli.config.clone(), socket)?,
        Mode::Ctl { socket, command } => {
            let socket = socket.unwrap_or_else(|| cfg.file.daemon.socket.clone());
            if !rollscan::daemon::ctl(&socket, &command)? {
                return Ok(ExitCode::FAILURE);
            }
        }
        Mode::Bench { repeat } => rollscan::bench::run(&cfg, repeat)?,
    }
    Ok(ExitCode::SUCCESS)
}
