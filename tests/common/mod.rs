//! Helpers shared by the integration tests: temporary folders, the built binary, the small rig.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

static N: AtomicUsize = AtomicUsize::new(0);

/// A fresh folder under the system temp dir, removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        let p = std::env::temp_dir().join(format!(
            "rollscan-test-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }

    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

pub fn small_rig() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/small-rig.toml")
}

/// The small rig's config path as a string argument.
pub fn small() -> String {
    small_rig().display().to_string()
}

/// Records seed `seed` of the small rig, with truth, into `dir/set`.
pub fn record_small(dir: &Path, seed: u64) -> PathBuf {
    let set = dir.join("set");
    let seed = seed.to_string();
    let o = rollscan(&[
        "--config",
        &small(),
        "simulate",
        "--seed",
        &seed,
        "--out",
        set.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    set
}

/// Runs the built `rollscan` with `args`.
pub fn rollscan(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_rollscan"))
        .args(args)
        .output()
        .expect("run rollscan")
}

/// Runs the binary and measures it: its output, and its own peak resident set in KiB. The binary
/// reports its VmHWM at exit (`ROLLSCAN_REPORT_PEAK_RSS`): that counts only its own address
/// space, while `wait4`'s `ru_maxrss` (the fallback) also takes in the test process's own peak
/// when the child was spawned by vfork (Linux records the old address space's high-water mark
/// at exec), which made the figure depend on what other tests held at the time.
// Waited for by wait4 (which reports its resource usage), not by `Child::wait`.
#[allow(dead_code, clippy::zombie_processes)]
pub fn rollscan_measured(args: &[&str]) -> (Output, u64) {
    use std::io::Read;
    use std::os::unix::process::ExitStatusExt;
    let mut child = Command::new(env!("CARGO_BIN_EXE_rollscan"))
        .args(args)
        .env("ROLLSCAN_REPORT_PEAK_RSS", "1")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run rollscan");
    let (mut out, mut err) = (Vec::new(), Vec::new());
    let mut so = child.stdout.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut v = Vec::new();
        so.read_to_end(&mut v).ok();
        v
    });
    child.stderr.take().unwrap().read_to_end(&mut err).ok();
    out.extend(reader.join().unwrap());
    let mut status = 0;
    // SAFETY: `rusage` is plain data that wait4 fills; the pid is our own unwaited child.
    let mut ru: libc::rusage = unsafe { std::mem::zeroed() };
    let pid = child.id() as libc::pid_t;
    let r = unsafe { libc::wait4(pid, &mut status, 0, &mut ru) };
    assert_eq!(r, pid, "wait4");
    let output = Output {
        status: std::process::ExitStatus::from_raw(status),
        stdout: out,
        stderr: err,
    };
    let reported = String::from_utf8_lossy(&output.stderr)
        .lines()
        .find_map(|l| {
            l.strip_prefix("rollscan peak RSS: ")?
                .strip_suffix(" KiB")?
                .parse()
                .ok()
        });
    (output, reported.unwrap_or(ru.ru_maxrss as u64))
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Entries of a folder (empty if it does not exist), hidden ones included.
pub fn entries(dir: &Path) -> Vec<String> {
    match std::fs::read_dir(dir) {
        Ok(rd) => rd
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect(),
        Err(_) => Vec::new(),
    }
}

/// Copies a folder tree.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), dst).unwrap();
        }
    }
}
