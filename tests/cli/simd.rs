//! The optimised paths against the baseline (issue 15): the same recorded frame set replayed with
//! `ROLLSCAN_SIMD=baseline` (SSE2 row loops and SMACOF lanes) and with the CPU's widest level
//! (AVX2 where the CPU has it) writes the same cloud and print, byte for byte. The unit tests
//! compare each fast loop with its scalar definition (smoothing bit for bit, the SMACOF sweep
//! within 1e-9 mm); this checks the whole chain on a simulated scan.

use crate::common::*;
use std::process::Command;

fn replay_with(set: &std::path::Path, spool: &std::path::Path, simd: Option<&str>) -> Vec<u8> {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_rollscan"));
    cmd.args([
        "--config",
        &small(),
        "replay",
        set.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
    ]);
    match simd {
        Some(v) => cmd.env("ROLLSCAN_SIMD", v),
        None => cmd.env_remove("ROLLSCAN_SIMD"),
    };
    let o = cmd.output().expect("run rollscan");
    assert!(o.status.success(), "{}", stderr(&o));
    o.stderr
}

fn scan_folder(spool: &std::path::Path) -> std::path::PathBuf {
    let dirs: Vec<_> = std::fs::read_dir(spool)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("report.json").is_file())
        .collect();
    assert_eq!(dirs.len(), 1, "{dirs:?}");
    dirs[0].clone()
}

#[test]
fn baseline_and_widest_simd_paths_write_identical_scans() {
    let tmp = TempDir::new("simd-paths");
    let set = record_small(tmp.path(), 11);
    let (a, b) = (tmp.path().join("baseline"), tmp.path().join("widest"));
    replay_with(&set, &a, Some("baseline"));
    replay_with(&set, &b, None);
    let (a, b) = (scan_folder(&a), scan_folder(&b));
    if rollscan::simd::cpu_level() == rollscan::simd::Level::Baseline {
        eprintln!("this CPU has no AVX2: both runs took the baseline path");
    }
    for file in ["cloud.ply", "print.png", "mask.png", "stretch.png"] {
        let (x, y) = (
            std::fs::read(a.join(file)).unwrap(),
            std::fs::read(b.join(file)).unwrap(),
        );
        assert!(!x.is_empty(), "{file} is empty");
        assert!(
            x == y,
            "{file} differs between the baseline and the widest SIMD path"
        );
    }
    // The report's decode and unwrap figures agree too (its times and ids do not).
    let report = |d: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(d.join("report.json")).unwrap()).unwrap()
    };
    let (ra, rb) = (report(&a), report(&b));
    for key in ["cameras", "cloud", "decode", "unwrap"] {
        assert_eq!(ra[key], rb[key], "report.json {key}");
    }
}
