//! The control socket's command language: one line of UTF-8 words in, one [`Command`] out.
//!
//! Parsing is pure (no daemon state), so every line a client can send is checked here, with its
//! numbers bounded, before the daemon acts on it; `fuzz/fuzz_targets/ctl.rs` feeds it any bytes.
//! The daemon resolves camera ids against its rig afterwards.

use crate::formats::finger::FingerPosition;

/// Longest command line the daemon reads (bytes, newline included); a longer one is refused
/// without being read further.
pub const MAX_LINE: usize = 4096;

/// Largest count a fault takes (`garbage N`, `drop-reply N`, `drop-frame CAMERA N`,
/// `lossy CAMERA K`): more than any test needs, small enough that counts never overflow.
pub const MAX_FAULT_COUNT: u64 = 1_000_000;
/// Longest delay a fault takes, ms (`late-switch MS`, `stall STAGE MS`): one hour.
pub const MAX_FAULT_MS: u64 = 3_600_000;

/// The processing stages a `stall` can hold up (`crate::progress` names).
pub const STALL_STAGES: [&str; 5] = ["decode", "unwrap", "render", "truth metrics", "write"];
/// The daemon's processing stages, which `inject fail STAGE` can fail once.
pub const FAIL_STAGES: [&str; 5] = ["decode", "merge", "unwrap", "render", "write"];

/// The faults `rollscan ctl inject` knows (simulated rig only); docs/testing.md lists them.
pub const FAULTS: &str = "garbage N | drop-reply N | silent | error OP | late-switch MS | \
                          finger | drop-frame CAMERA N | lossy CAMERA K | \
                          camera-timeout CAMERA | camera-gone CAMERA | \
                          stall STAGE MS | clear";

/// A control command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Command {
    Status,
    /// Scan now and reply when the scan is done (`scan [--finger POSITION]`: the finger it
    /// holds, else `output.finger`).
    Scan(Option<FingerPosition>),
    /// Queue a scan and reply at once (`trigger [--finger POSITION]`).
    Trigger(Option<FingerPosition>),
    Reload,
    /// Show the printed target's capture sequence (white, then the schedule along u and v),
    /// record every camera's frames as the next pose of calibration session `.0` (a plain name:
    /// the folder `output.spool_dir/calibration/NAME`) and reply when written.
    CalibrateCapture(String),
    /// Clear every injected fault.
    Clear,
    Inject(Fault),
}

/// A fault to inject into the simulated rig. Camera ids are as the client wrote them (at most
/// 64 bytes); the daemon looks them up.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Fault {
    Clear,
    /// Hold the named stage (one of [`STALL_STAGES`]) for this long, ms.
    Stall(&'static str, u64),
    /// Fail the next scan in the named processing stage (one of [`FAIL_STAGES`]), once.
    Fail(&'static str),
    Garbage(u32),
    DropReply(u32),
    Silent,
    /// The projector command (its name, case-insensitive, as `hw::protocol::Op`'s Debug).
    Error(String),
    LateSwitchMs(u64),
    Finger,
    DropFrame(String, u32),
    Lossy(String, u32),
    CameraTimeout(String),
    CameraGone(String),
}

/// Parses one command line (the bytes as read, newline included or not). The error never
/// repeats the input beyond a short, plain first word.
pub fn parse(raw: &[u8]) -> Result<Command, String> {
    if raw.len() > MAX_LINE {
        return Err(format!("command line longer than {MAX_LINE} bytes"));
    }
    let line = std::str::from_utf8(raw).map_err(|_| "the command line is not UTF-8 text")?;
    let words: Vec<&str> = line.split_whitespace().collect();
    Ok(match words.as_slice() {
        ["status"] => Command::Status,
        ["scan"] => Command::Scan(None),
        ["trigger"] => Command::Trigger(None),
        [w @ ("scan" | "trigger"), "--finger", f] => {
            let f: FingerPosition = f.parse().map_err(|_| {
                format!(
                    "{w} --finger: {} is not a finger position (right-thumb … right-little, \
                     left-thumb … left-little, unknown)",
                    quoted(Some(f)).trim()
                )
            })?;
            if *w == "scan" {
                Command::Scan(Some(f))
            } else {
                Command::Trigger(Some(f))
            }
        }
        ["reload"] => Command::Reload,
        ["calibrate-capture", name] => {
            let plain = !name.is_empty()
                && name.len() <= 64
                && !name.starts_with('.')
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'));
            if !plain {
                return Err(
                    "calibrate-capture: the session name must be 1–64 of A–Z a–z 0–9 . _ - and \
                     not start with a dot"
                        .into(),
                );
            }
            Command::CalibrateCapture(name.to_string())
        }
        ["clear"] => Command::Clear,
        ["inject", rest @ ..] => Command::Inject(parse_fault(rest)?),
        _ => {
            return Err(format!(
                "unknown command{} (status, scan [--finger F], trigger [--finger F], reload, \
                 calibrate-capture SESSION, inject FAULT…, clear)",
                quoted(words.first().copied())
            ));
        }
    })
}

/// ` "word"` for an error message when the word is short and plain (the input is the
/// client's, of any content), else nothing.
fn quoted(w: Option<&str>) -> String {
    match w {
        Some(w) if w.len() <= 32 && w.chars().all(|c| c.is_ascii_alphanumeric() || c == '-') => {
            format!(" {w:?}")
        }
        _ => String::new(),
    }
}

fn number(w: &str, max: u64) -> Result<u64, String> {
    let n: u64 = w
        .parse()
        .map_err(|_| format!("not a number{}", quoted(Some(w))))?;
    if n > max {
        return Err(format!("{n} is above the limit of {max}"));
    }
    Ok(n)
}

fn count(w: &str) -> Result<u32, String> {
    number(w, MAX_FAULT_COUNT).map(|n| n as u32)
}

fn camera(w: &str) -> Result<String, String> {
    if w.len() > 64 {
        return Err("a camera id longer than 64 bytes".into());
    }
    Ok(w.to_string())
}

fn parse_fault(words: &[&str]) -> Result<Fault, String> {
    Ok(match words {
        ["clear"] => Fault::Clear,
        ["stall", stage, ms] => Fault::Stall(
            STALL_STAGES
                .into_iter()
                .find(|s| s == stage)
                .ok_or_else(|| {
                    format!(
                        "no processing stage{} (stages: {})",
                        quoted(Some(stage)),
                        STALL_STAGES.join(", ")
                    )
                })?,
            number(ms, MAX_FAULT_MS)?,
        ),
        // `stall "truth metrics" MS` cannot be written as one word: accept it as two.
        ["stall", "truth", "metrics", ms] => {
            Fault::Stall("truth metrics", number(ms, MAX_FAULT_MS)?)
        }
        ["fail", stage] => Fault::Fail(FAIL_STAGES.into_iter().find(|s| s == stage).ok_or_else(
            || {
                format!(
                    "no processing stage{} (stages: {})",
                    quoted(Some(stage)),
                    FAIL_STAGES.join(", ")
                )
            },
        )?),
        ["garbage", n] => Fault::Garbage(count(n)?),
        ["drop-reply", n] => Fault::DropReply(count(n)?),
        ["silent"] => Fault::Silent,
        ["error", op] if op.len() <= 32 => Fault::Error(op.to_string()),
        ["late-switch", ms] => Fault::LateSwitchMs(number(ms, MAX_FAULT_MS)?),
        ["finger"] => Fault::Finger,
        ["drop-frame", cam, n] => Fault::DropFrame(camera(cam)?, count(n)?),
        ["lossy", cam, k] => Fault::Lossy(camera(cam)?, count(k)?),
        ["camera-timeout", cam] => Fault::CameraTimeout(camera(cam)?),
        ["camera-gone", cam] => Fault::CameraGone(camera(cam)?),
        _ => {
            return Err(format!(
                "unknown fault{}; faults: {FAULTS}",
                quoted(words.first().copied())
            ));
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_parse_and_numbers_are_bounded() {
        assert_eq!(parse(b"status\n"), Ok(Command::Status));
        assert_eq!(parse(b"  scan  "), Ok(Command::Scan(None)));
        assert_eq!(
            parse(b"scan --finger left-ring\n"),
            Ok(Command::Scan(Some(FingerPosition::LeftRing)))
        );
        assert_eq!(
            parse(b"trigger --finger right-thumb"),
            Ok(Command::Trigger(Some(FingerPosition::RightThumb)))
        );
        assert!(parse(b"scan --finger right-toe").is_err());
        assert!(parse(b"scan --finger").is_err());
        assert_eq!(
            parse(b"inject drop-frame cam1 3\n"),
            Ok(Command::Inject(Fault::DropFrame("cam1".into(), 3)))
        );
        assert_eq!(
            parse(b"inject stall unwrap 2000"),
            Ok(Command::Inject(Fault::Stall("unwrap", 2000)))
        );
        assert_eq!(
            parse(b"inject stall truth metrics 5"),
            Ok(Command::Inject(Fault::Stall("truth metrics", 5)))
        );
        // Counts that would overflow the fault counters, or a delay ×1000 past u64.
        let e = parse(b"inject garbage 4294967296").unwrap_err();
        assert!(e.contains("above the limit of 1000000"), "{e}");
        let e = parse(b"inject late-switch 18446744073709551615").unwrap_err();
        assert!(e.contains("above the limit"), "{e}");
        assert!(
            parse(b"inject garbage -1")
                .unwrap_err()
                .contains("not a number")
        );
        // Not echoed: a long or odd first word is left out of the error.
        let long = "x".repeat(100);
        assert!(!parse(long.as_bytes()).unwrap_err().contains("xxx"));
        assert_eq!(
            parse(b"fly\n").unwrap_err(),
            "unknown command \"fly\" (status, scan [--finger F], trigger [--finger F], reload, \
             calibrate-capture SESSION, inject FAULT…, clear)"
        );
        assert_eq!(
            parse(b"calibrate-capture lab-2026.12\n"),
            Ok(Command::CalibrateCapture("lab-2026.12".into()))
        );
        for bad in ["../etc", ".hidden", "a/b", ""] {
            let line = format!("calibrate-capture {bad}");
            assert!(parse(line.as_bytes()).is_err(), "{bad:?}");
        }
        assert!(parse(&[0xff, 0xfe]).unwrap_err().contains("not UTF-8"));
        assert!(
            parse(&vec![b'a'; MAX_LINE + 1])
                .unwrap_err()
                .contains("longer than")
        );
    }
}
