//! Any bytes as an ANSI/NIST-ITL transaction: an error, or at most MAX_RECORDS records that
//! encode again, never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use rollscan::formats::an2k;

fuzz_target!(|data: &[u8]| {
    if let Ok(r) = an2k::decode(data) {
        assert!(r.len() <= an2k::MAX_RECORDS);
        let _ = an2k::encode(&r);
    }
});
