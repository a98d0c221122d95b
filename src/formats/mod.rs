//! The fingerprint formats AFIS systems take (docs/outputs.md): WSQ images ([`wsq`]),
//! ANSI/NIST-ITL transactions ([`an2k`]), ISO/IEC 19794-4 finger image records ([`iso19794`]),
//! and the finger positions and impression types they label images with ([`finger`]).

pub mod an2k;
pub mod finger;
pub mod iso19794;
pub mod wsq;

use anyhow::{Context, Result, bail};
use std::path::Path;

/// Largest WSQ file read, bytes (an uncompressed image of the decoder's pixel limit).
pub const MAX_WSQ_BYTES: u64 = wsq::MAX_PIXELS;

/// `rollscan wsq`: a WSQ input is decoded to an 8-bit gray PNG, an 8-bit gray PNG encoded to
/// WSQ at `bitrate` (its pHYs resolution recorded, else `ppi`).
pub fn convert_wsq(input: &Path, out: &Path, bitrate: f32, ppi: u32) -> Result<()> {
    let bytes = crate::limits::read_bounded(input, MAX_WSQ_BYTES.max(crate::limits::MAX_PNG_BYTES))
        .map_err(|e| anyhow::anyhow!("{}: {e}", input.display()))?;
    let encoded = if bytes.starts_with(&[0xff, 0xa0]) {
        let d = wsq::decode(&bytes).with_context(|| format!("{}", input.display()))?;
        crate::output::png_gray8(d.width, d.height, &d.pixels, d.ppi.map(|p| p as f64))
    } else {
        let png = crate::output::read_gray_png(&bytes)
            .map_err(|e| anyhow::anyhow!("{}: {e}", input.display()))?;
        if png.bit_depth != 8 {
            bail!(
                "{}: a {}-bit PNG; WSQ takes 8-bit gray",
                input.display(),
                png.bit_depth
            );
        }
        let ppi = png
            .pixels_per_metre
            .map(|m| (m as f64 * 0.0254).round() as u32)
            .filter(|&p| p > 0)
            .unwrap_or(ppi);
        wsq::encode(&png.samples8, png.width, png.height, ppi, bitrate, None)
            .with_context(|| format!("{}", input.display()))?
    };
    crate::output::write_atomic(out, &encoded).with_context(|| format!("writing {}", out.display()))
}
