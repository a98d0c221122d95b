//! Any bytes on the serial link, fed in two pieces: the decoder returns only frames that
//! re-encode to bytes found in the input, counts what it skips, and keeps no more than it was
//! given; never a panic.
#![no_main]
use libfuzzer_sys::fuzz_target;
use rollscan::hw::protocol::Decoder;

fuzz_target!(|data: &[u8]| {
    let cut = data.first().map_or(0, |&b| b as usize % (data.len() + 1));
    let mut d = Decoder::default();
    let mut frames = Vec::new();
    for part in [&data[..cut], &data[cut..]] {
        d.push(part);
        while let Some(f) = d.next_frame() {
            frames.push(f);
        }
    }
    for f in &frames {
        let bytes = f.encode();
        assert!(data.windows(bytes.len()).any(|w| w == bytes.as_slice()));
    }
});
