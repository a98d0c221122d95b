//! The limits every count, size and dimension read from a file is checked against *before*
//! anything is allocated for it (docs/config.md, "Limits"). They are far above anything a
//! fingerprint scanner produces and far below what would exhaust a scanner host: each bounds the
//! memory an input can make rollscan allocate to a few hundred MB.

/// Longest side of a camera or projector image, pixels.
pub const MAX_IMAGE_SIDE: u32 = 16_384;
/// Most pixels in one image (a 16-bit frame of this size is 64 MiB).
pub const MAX_IMAGE_PIXELS: u64 = 32 * 1024 * 1024;
/// Most cameras in a rig or frame set.
pub const MAX_CAMERAS: usize = 16;
/// Most levels in a pattern schedule, and phase steps in a level.
pub const MAX_LEVELS: usize = 8;
pub const MAX_STEPS: u32 = 64;
/// Largest manifest (frameset.toml), calibration or config file, bytes.
pub const MAX_TEXT_FILE_BYTES: u64 = 16 * 1024 * 1024;
/// Largest PNG file read as a frame or a print, bytes (an incompressible 16-bit frame of
/// `MAX_IMAGE_PIXELS` with PNG's overhead fits).
pub const MAX_PNG_BYTES: u64 = 2 * MAX_IMAGE_PIXELS + 16 * 1024 * 1024;
/// Most vertices in a PLY cloud (a scan of the default rig at full resolution has ~0.75 M), and
/// the largest PLY file, bytes.
pub const MAX_PLY_VERTICES: usize = 20_000_000;
pub const MAX_PLY_BYTES: u64 = 2 * 1024 * 1024 * 1024;
/// Longest PLY header, bytes.
/// Most vertices of the unwrap's base grid (cells of `unwrap.base.cell_mm` over the finger's
/// surface): 4 Mi, 100× a large thumb at the default 0.25 mm.
pub const MAX_BASE_CELLS: u64 = 4 * 1024 * 1024;
/// Most landmark-to-vertex geodesic distances the flattening holds (`unwrap.flatten.landmarks`
/// × base vertices): 64 Mi (512 MB of f64).
pub const MAX_LANDMARK_DISTANCES: u64 = 64 * 1024 * 1024;
pub const MAX_PLY_HEADER_BYTES: usize = 64 * 1024;

/// Reads a whole file if it is at most `max` bytes (checked on its metadata first, and again
/// while reading, so a file that grows meanwhile is cut off, not read to the end).
pub fn read_bounded(path: &std::path::Path, max: u64) -> Result<Vec<u8>, String> {
    use std::io::Read;
    let f = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let len = f.metadata().map_err(|e| format!("cannot read: {e}"))?.len();
    if len > max {
        return Err(format!("{len} bytes, more than the limit of {max}"));
    }
    let mut buf = Vec::with_capacity(len as usize);
    f.take(max + 1)
        .read_to_end(&mut buf)
        .map_err(|e| format!("cannot read: {e}"))?;
    if buf.len() as u64 > max {
        return Err(format!("more than the limit of {max} bytes"));
    }
    Ok(buf)
}

/// Checks an image size against the limits; the message says which.
pub fn check_image_size(width: u64, height: u64) -> Result<(), String> {
    if width == 0 || height == 0 {
        return Err(format!("{width}×{height}: must be positive"));
    }
    if width > MAX_IMAGE_SIDE as u64 || height > MAX_IMAGE_SIDE as u64 {
        return Err(format!(
            "{width}×{height}: a side is longer than the limit of {MAX_IMAGE_SIDE} pixels"
        ));
    }
    if width * height > MAX_IMAGE_PIXELS {
        return Err(format!(
            "{width}×{height}: more than the limit of {MAX_IMAGE_PIXELS} pixels"
        ));
    }
    Ok(())
}
