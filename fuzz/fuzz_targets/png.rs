//! Any bytes as a frame expected to be 32 × 24: an error, or a 32 × 24 grey image with its
//! samples; never a panic, and never a buffer sized by a header that says otherwise.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(img) = rollscan::output::read_gray_png_as(data, Some((32, 24))) {
        assert_eq!((img.width, img.height), (32, 24));
        let n = img.samples8.len().max(img.samples16.len());
        assert_eq!(n, 32 * 24);
    }
});
