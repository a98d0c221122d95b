//! Batch replay (docs/batch.md): many frame sets, some damaged, through `rollscan replay` with
//! its summary, resume, shards and progress output.

use crate::common::{TempDir, copy_tree, record_small, rollscan, small, stderr};
use serde_json::Value;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// 20 frame sets under `root/archive` (copies of two recordings, in two sub-folders), three of
/// them damaged: set-04 lacks a frame, set-09's manifest has a bad bit depth, set-13 has a
/// truncated frame. A folder without a set is beside them. Returns (archive, damaged: set →
/// what its error must name).
fn archive(root: &Path) -> (PathBuf, Vec<(String, &'static str)>) {
    let recs = [
        record_small(&root.join("r1"), 1),
        record_small(&root.join("r2"), 2),
    ];
    let arch = root.join("archive");
    let mut damaged = Vec::new();
    for k in 0..20 {
        let set = arch
            .join(if k < 10 { "day-1" } else { "day-2" })
            .join(format!("set-{k:02}"));
        copy_tree(&recs[k % 2], &set);
        match k {
            4 => {
                std::fs::remove_file(set.join("cam-left/003.png")).unwrap();
                damaged.push((set.display().to_string(), "cam-left/003.png"));
            }
            9 => {
                let m = set.join("frameset.toml");
                let t = std::fs::read_to_string(&m).unwrap();
                std::fs::write(&m, t.replacen("bit_depth = 8", "bit_depth = 12", 1)).unwrap();
                damaged.push((set.display().to_string(), "bit_depth"));
            }
            13 => {
                let f = set.join("cam-right/007.png");
                let b = std::fs::read(&f).unwrap();
                std::fs::write(&f, &b[..b.len() / 3]).unwrap();
                damaged.push((set.display().to_string(), "cam-right/007.png"));
            }
            _ => {}
        }
    }
    std::fs::create_dir_all(arch.join("notes")).unwrap();
    std::fs::write(arch.join("notes/readme.txt"), "not a frame set").unwrap();
    (arch, damaged)
}

fn records(jsonl: &Path) -> Vec<Value> {
    std::fs::read_to_string(jsonl)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn replay(args: &[&str]) -> std::process::Output {
    let mut a = vec!["--config", &small_str(), "replay"]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
    a.extend(args.iter().map(|s| s.to_string()));
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    rollscan(&refs)
}

fn small_str() -> &'static str {
    Box::leak(small().into_boxed_str())
}

/// Keep-going over 20 sets with 2 jobs: every set in the summary (JSON lines and CSV) with its
/// status, the damaged ones failed with errors naming the file or field, the digest on stderr,
/// exit status 1; then the same summary split by shards: 0/3, 1/3, 2/3 partition the sets
/// exactly and their merged summary equals the unsharded one; and a rerun skips everything.
#[test]
fn a_batch_keeps_going_records_every_set_and_shards_partition_it() {
    let t = TempDir::new("batch");
    let (arch, damaged) = archive(t.path());
    let spool = t.path().join("spool");
    let o = replay(&[
        arch.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
        "--no-unwrap",
        "--jobs",
        "2",
        "--keep-going",
    ]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    let all = records(&spool.join("replay-summary.jsonl"));
    assert_eq!(all.len(), 20, "{err}");
    let sets: BTreeSet<String> = all
        .iter()
        .map(|r| r["set"].as_str().unwrap().into())
        .collect();
    assert_eq!(sets.len(), 20);
    for r in &all {
        let set = r["set"].as_str().unwrap();
        match damaged.iter().find(|(s, _)| s == set) {
            Some((_, names)) => {
                assert_eq!(r["status"], "failed", "{r}");
                let e = r["error"].as_str().unwrap();
                assert!(e.contains(names), "{set}: {e}");
            }
            None => {
                assert_eq!(r["status"], "ok", "{r}");
                assert!(
                    Path::new(r["scan_folder"].as_str().unwrap())
                        .join("cloud.ply")
                        .is_file()
                );
                // Truth travels with simulated sets: the decode metrics are in the summary.
                assert_eq!(r["metrics"]["fringe_order_errors"], 0.0, "{r}");
                assert!(
                    r["metrics"]["proj_coord_rms_px"].as_f64().unwrap() < 0.2,
                    "{r}"
                );
            }
        }
    }
    let csv = std::fs::read_to_string(spool.join("replay-summary.csv")).unwrap();
    assert_eq!(csv.lines().count(), 21, "{csv}");
    assert!(csv.starts_with("set,status,scan_folder,error,"));
    assert!(
        err.contains("20 sets: 17 ok, 0 not a finger, 3 failed")
            && err.contains("failures by cause"),
        "{err}"
    );
    // Stdout lists the scan folders of the sets that worked.
    assert_eq!(String::from_utf8_lossy(&o.stdout).lines().count(), 17);

    // A rerun with the same config and summary redoes nothing.
    let o = replay(&[
        arch.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
        "--no-unwrap",
    ]);
    assert!(
        stderr(&o).contains("20 set(s) already done"),
        "{}",
        stderr(&o)
    );
    assert_eq!(records(&spool.join("replay-summary.jsonl")).len(), 20);

    // Shards: each its own summary; together every set exactly once.
    let mut shard_files = Vec::new();
    let mut seen: Vec<String> = Vec::new();
    for k in 0..3 {
        let sp = t.path().join(format!("shard-{k}"));
        let shard = format!("{k}/3");
        let o = replay(&[
            arch.to_str().unwrap(),
            "--out",
            sp.to_str().unwrap(),
            "--no-unwrap",
            "--shard",
            &shard,
        ]);
        assert!(
            o.status.code() == Some(0) || o.status.code() == Some(1),
            "{}",
            stderr(&o)
        );
        let f = sp.join(format!("replay-summary-{k}-of-3.jsonl"));
        let rs = records(&f);
        assert!(
            !rs.is_empty() && rs.len() < 20,
            "shard {k}: {} sets",
            rs.len()
        );
        seen.extend(rs.iter().map(|r| r["set"].as_str().unwrap().to_string()));
        shard_files.push(f);
    }
    let seen_set: BTreeSet<String> = seen.iter().cloned().collect();
    assert_eq!(seen.len(), 20, "a set in two shards");
    assert_eq!(seen_set, sets, "shards do not cover the sets");
    let merged = t.path().join("merged");
    let mut args = vec!["merge-summaries".to_string()];
    args.extend(shard_files.iter().map(|f| f.display().to_string()));
    args.extend(["--out".into(), merged.display().to_string()]);
    let refs: Vec<&str> = args.iter().map(String::as_str).collect();
    let o = rollscan(&refs);
    assert!(o.status.success(), "{}", stderr(&o));
    // Equal to the unsharded summary in everything but where and how fast each set ran.
    let strip = |v: &Value| {
        let mut v = v.clone();
        for k in ["scan_folder", "wall_ms", "stages"] {
            v.as_object_mut().unwrap().remove(k);
        }
        v
    };
    let key = |v: &Value| v["set"].as_str().unwrap().to_string();
    let mut a: Vec<Value> = all.iter().map(strip).collect();
    let mut b: Vec<Value> = records(&PathBuf::from(format!("{}.jsonl", merged.display())))
        .iter()
        .map(strip)
        .collect();
    a.sort_by_key(key);
    b.sort_by_key(key);
    assert_eq!(a, b);

    // --fail-fast, one job: the sets in order up to the first damaged one (set-04), then none.
    let ff = t.path().join("fail-fast");
    let o = replay(&[
        arch.to_str().unwrap(),
        "--out",
        ff.to_str().unwrap(),
        "--no-unwrap",
        "--fail-fast",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let rs = records(&ff.join("replay-summary.jsonl"));
    let status: Vec<&str> = rs.iter().map(|r| r["status"].as_str().unwrap()).collect();
    assert_eq!(status, ["ok", "ok", "ok", "ok", "failed"], "{rs:?}");
    assert!(rs[4]["set"].as_str().unwrap().ends_with("set-04"));
}

/// A run killed part-way and started again finishes the rest without redoing any set the
/// summary already holds; a torn last line is ignored.
#[test]
fn a_killed_batch_resumes_where_it_stopped() {
    let t = TempDir::new("resume");
    let (arch, _) = archive(t.path());
    let spool = t.path().join("spool");
    let summary = spool.join("replay-summary.jsonl");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rollscan"))
        .args(["--config", small_str(), "replay", arch.to_str().unwrap()])
        .args([
            "--out",
            spool.to_str().unwrap(),
            "--no-unwrap",
            "--jobs",
            "1",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    loop {
        let n = std::fs::read_to_string(&summary).map_or(0, |s| s.lines().count());
        if n >= 6 {
            break;
        }
        assert!(t0.elapsed().as_secs() < 120, "the batch made no progress");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let first = records(&summary);
    assert!(first.len() < 20, "finished before it was killed");
    // A torn line, as a kill during a write leaves it: cut, not read.
    let mut text = std::fs::read_to_string(&summary).unwrap();
    text.push_str("{\"set\": \"torn");
    std::fs::write(&summary, text).unwrap();
    let o = replay(&[
        arch.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
        "--no-unwrap",
    ]);
    let err = stderr(&o);
    assert!(
        err.contains(&format!("{} set(s) already done", first.len())),
        "{err}"
    );
    let text = std::fs::read_to_string(&summary).unwrap();
    let later: Vec<Value> = text
        .lines()
        .skip(first.len())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let done: BTreeSet<&str> = first.iter().map(|r| r["set"].as_str().unwrap()).collect();
    for r in &later {
        assert!(!done.contains(r["set"].as_str().unwrap()), "redone: {r}");
    }
    assert_eq!(first.len() + later.len(), 20, "{err}");
}

/// On a terminal the batch draws a progress bar; piped, it logs plain lines instead.
#[test]
fn progress_is_a_bar_on_a_terminal_and_lines_when_piped() {
    let t = TempDir::new("progress");
    let set = record_small(t.path(), 3);
    let list = t.path().join("sets.txt");
    std::fs::write(
        &list,
        format!("# three copies\n{0}\n{0}-b\n\n{0}-c\n", set.display()),
    )
    .unwrap();
    copy_tree(&set, &PathBuf::from(format!("{}-b", set.display())));
    copy_tree(&set, &PathBuf::from(format!("{}-c", set.display())));
    let args = |spool: &Path| {
        vec![
            "--config".to_string(),
            small(),
            "replay".into(),
            "--list".into(),
            list.display().to_string(),
            "--out".into(),
            spool.display().to_string(),
            "--no-unwrap".into(),
        ]
    };
    // Piped.
    let o = rollscan(
        &args(&t.path().join("piped"))
            .iter()
            .map(String::as_str)
            .collect::<Vec<_>>(),
    );
    let piped = stderr(&o);
    assert!(o.status.success(), "{piped}");
    assert!(piped.contains("replay: 3/3 sets"), "{piped}");
    assert!(!piped.contains('\r') && !piped.contains("ETA"), "{piped:?}");
    // On a pseudo-terminal.
    let (mut master, mut slave) = (-1, -1);
    // SAFETY: openpty writes two new descriptors into the locals; no names or settings passed.
    let rc = unsafe {
        libc::openpty(
            &mut master,
            &mut slave,
            std::ptr::null_mut(),
            std::ptr::null(),
            std::ptr::null(),
        )
    };
    assert_eq!(rc, 0);
    use std::os::fd::FromRawFd;
    // SAFETY: both descriptors were just opened by openpty and are owned here only.
    let (master, slave) = unsafe {
        (
            std::fs::File::from_raw_fd(master),
            std::os::fd::OwnedFd::from_raw_fd(slave),
        )
    };
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rollscan"))
        .args(args(&t.path().join("tty")))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::from(slave))
        .spawn()
        .unwrap();
    let reader = std::thread::spawn(move || {
        let mut out = Vec::new();
        let mut m = master;
        let mut buf = [0u8; 4096];
        loop {
            match std::io::Read::read(&mut m, &mut buf) {
                Ok(0) | Err(_) => break, // EIO once the child closed the terminal
                Ok(n) => out.extend_from_slice(&buf[..n]),
            }
        }
        String::from_utf8_lossy(&out).into_owned()
    });
    assert!(child.wait().unwrap().success());
    let tty = reader.join().unwrap();
    assert!(tty.contains("sets ·") && tty.contains('\r'), "{tty:?}");
    assert!(!tty.contains("replay: 3/3 sets"), "{tty:?}");
}
