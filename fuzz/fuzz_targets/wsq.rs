//! Any bytes as a WSQ file: an error or an image of the size its header says, never a panic
//! and never more than the pixel limit's memory.
#![no_main]
use libfuzzer_sys::fuzz_target;
use rollscan::formats::wsq;

fuzz_target!(|data: &[u8]| {
    if let Ok(d) = wsq::decode(data) {
        assert_eq!(d.pixels.len() as u64, d.width as u64 * d.height as u64);
        assert!(d.pixels.len() as u64 <= wsq::MAX_PIXELS);
    }
});
