//! Any text as a `--schedule` name: an error or a schedule that validates, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use rollscan::algo::phase::FringeOrientation;

fuzz_target!(|data: &[u8]| {
    if let Ok(s) = std::str::from_utf8(data)
        && let Ok(sch) = rollscan::import::parse_schedule(s, FringeOrientation::Vertical, 1)
    {
        assert!(sch.validate().is_ok());
        assert!(sch.frame_count() <= 8 * 64);
    }
});
