//! Any text as a frame set manifest (`frameset.toml`): an error, or a manifest whose devices
//! validate, whose schedule is within `limits`, and which names exactly one frame per camera and
//! pattern; never a panic. (The frames themselves are the `png` target's.)
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(m) = rollscan::hw::replay::check_manifest(text, Path::new("frameset.toml")) {
        let n = m.manifest.patterns.frame_count();
        assert!(n <= 8 * 64);
        assert_eq!(m.slots.len(), m.calibration.cameras.len());
        for row in &m.slots {
            assert_eq!(row.len(), n);
            assert!(row.iter().all(|&k| k < m.manifest.frames.len()));
        }
    }
});
