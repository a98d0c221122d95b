//! Any bytes as a PLY cloud: an error, or a cloud no larger than the limit and the file allow;
//! never a panic, an abort or an allocation the file's size does not justify.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(c) = rollscan::ply::read_ply(data) {
        assert!(c.points.len() <= rollscan::limits::MAX_PLY_VERTICES);
        // ASCII: at least 2 bytes per value, 3 values per vertex; binary: at least 3 bytes.
        assert!(c.points.len() * 3 <= data.len());
    }
});
