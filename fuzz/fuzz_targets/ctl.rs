//! Any bytes as a control-socket line: an error, or a command whose numbers are within their
//! documented limits; never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use rollscan::ctl::{Command, Fault, MAX_FAULT_COUNT, MAX_FAULT_MS, MAX_LINE, parse};

fuzz_target!(|data: &[u8]| {
    match parse(data) {
        Ok(Command::Inject(f)) => {
            assert!(data.len() <= MAX_LINE);
            match f {
                Fault::Garbage(n) | Fault::DropReply(n) => assert!(n as u64 <= MAX_FAULT_COUNT),
                Fault::DropFrame(c, n) | Fault::Lossy(c, n) => {
                    assert!(n as u64 <= MAX_FAULT_COUNT && c.len() <= 64)
                }
                Fault::LateSwitchMs(ms) | Fault::Stall(_, ms) => assert!(ms <= MAX_FAULT_MS),
                _ => {}
            }
        }
        Ok(_) => assert!(data.len() <= MAX_LINE),
        // An error never repeats more than a short plain word of the input.
        Err(e) => assert!(e.len() < 400, "{e}"),
    }
});
