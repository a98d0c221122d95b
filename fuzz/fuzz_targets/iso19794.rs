//! Any bytes as an ISO/IEC 19794-4 record: an error, or representations that encode again
//! to a record of the same length, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use rollscan::formats::iso19794;

fuzz_target!(|data: &[u8]| {
    if let Ok(r) = iso19794::decode(data) {
        assert_eq!(iso19794::encode(&r).unwrap().len(), data.len());
    }
});
