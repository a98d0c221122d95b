//! Frames from other systems: BMP, PNG (8/16-bit), TIFF (8/16-bit) and PGM/PPM files, read with
//! the `image` crate, found by a glob and put in capture order by a sort rule.
//!
//! Colour frames become gray by a stated rule (docs/import.md): Rec. 601 luma
//! `Y = 0.299 R + 0.587 G + 0.114 B` (rounded), or one channel. The header's size is checked
//! against the calibration before any pixel is decoded, so a file that claims a huge image
//! costs nothing.

use crate::types::Pixels;
use std::path::{Path, PathBuf};

/// How colour frames become gray.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum GrayRule {
    /// Rec. 601 luma: 0.299 R + 0.587 G + 0.114 B.
    Luma,
    Red,
    Green,
    Blue,
}

impl GrayRule {
    /// The gray value of one colour pixel (rounded for luma; fits the channels' type).
    fn pick(self, r: impl Into<f64>, g: impl Into<f64>, b: impl Into<f64>) -> f64 {
        let (r, g, b) = (r.into(), g.into(), b.into());
        match self {
            GrayRule::Luma => (0.299 * r + 0.587 * g + 0.114 * b).round(),
            GrayRule::Red => r,
            GrayRule::Green => g,
            GrayRule::Blue => b,
        }
    }
}

/// How the files a glob matched are put in capture order.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum SortRule {
    /// Digit runs compare as numbers: `img2` before `img10`.
    Natural,
    /// Plain byte order of the names.
    Name,
}

/// File extensions read as frames.
pub const EXTENSIONS: &[&str] = &["bmp", "png", "tif", "tiff", "pgm", "ppm", "pnm"];

/// Whether `name` matches `pattern` (`*` any run, `?` one character; no path separators).
pub fn glob_match(pattern: &str, name: &str) -> bool {
    fn m(p: &[char], n: &[char]) -> bool {
        match (p.first(), n.first()) {
            (None, None) => true,
            (Some('*'), _) => m(&p[1..], n) || (!n.is_empty() && m(p, &n[1..])),
            (Some('?'), Some(_)) => m(&p[1..], &n[1..]),
            (Some(a), Some(b)) if a == b => m(&p[1..], &n[1..]),
            _ => false,
        }
    }
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    m(&p, &n)
}

fn natural_key(s: &str) -> Vec<(u8, u128, String)> {
    let mut out = Vec::new();
    let mut chars = s.chars().peekable();
    while let Some(&c) = chars.peek() {
        let mut run = String::new();
        let digits = c.is_ascii_digit();
        while let Some(&d) = chars.peek() {
            if d.is_ascii_digit() != digits {
                break;
            }
            run.push(d);
            chars.next();
        }
        if digits {
            out.push((0, run.parse().unwrap_or(u128::MAX), run));
        } else {
            out.push((1, 0, run));
        }
    }
    out
}

/// The frame files in `dir` matching `pattern` (a file-name glob; `dir` may be a sub-folder
/// path given with it), in `sort` order.
pub fn find_frames(dir: &Path, pattern: &str, sort: SortRule) -> Result<Vec<PathBuf>, String> {
    let (sub, pat) = match pattern.rsplit_once('/') {
        Some((s, p)) => (dir.join(s), p),
        None => (dir.to_path_buf(), pattern),
    };
    let rd = std::fs::read_dir(&sub).map_err(|e| format!("{}: cannot read: {e}", sub.display()))?;
    let mut names: Vec<String> = Vec::new();
    for e in rd {
        let e = e.map_err(|e| format!("{}: {e}", sub.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let ext = name.rsplit_once('.').map(|x| x.1.to_ascii_lowercase());
        let is_frame = ext.is_some_and(|x| EXTENSIONS.contains(&x.as_str()));
        if is_frame && glob_match(pat, &name) && e.file_type().is_ok_and(|t| t.is_file()) {
            names.push(name);
        }
    }
    match sort {
        SortRule::Natural => names.sort_by_key(|n| natural_key(n)),
        SortRule::Name => names.sort(),
    }
    Ok(names.into_iter().map(|n| sub.join(n)).collect())
}

/// A frame read from a file.
pub struct ReadFrame {
    pub width: u32,
    pub height: u32,
    pub pixels: Pixels,
}

/// Reads one frame, refusing before decoding if its header's size is not `want` (w, h).
pub fn read_frame(path: &Path, want: (u32, u32), gray: GrayRule) -> Result<ReadFrame, String> {
    use image::{DynamicImage, ImageReader};
    let reader = ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| format!("{}: cannot open: {e}", path.display()))?;
    let dims = reader
        .into_dimensions()
        .map_err(|e| format!("{}: not a readable image: {e}", path.display()))?;
    if dims != want {
        return Err(format!(
            "{}: frame is {}×{}, the camera is calibrated at {}×{}",
            path.display(),
            dims.0,
            dims.1,
            want.0,
            want.1
        ));
    }
    // Decode with the size known: the limits stop a decoder that disagrees with its header.
    let mut r = ImageReader::open(path)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| format!("{}: cannot open: {e}", path.display()))?;
    r.limits({
        let mut l = image::Limits::default();
        l.max_image_width = Some(want.0);
        l.max_image_height = Some(want.1);
        l.max_alloc = Some(want.0 as u64 * want.1 as u64 * 8 + (1 << 20));
        l
    });
    let img = r
        .decode()
        .map_err(|e| format!("{}: not a readable image: {e}", path.display()))?;
    let pick8 = |rgb: &[u8]| gray.pick(rgb[0], rgb[1], rgb[2]) as u8;
    let pick16 = |rgb: &[u16]| gray.pick(rgb[0], rgb[1], rgb[2]) as u16;
    let pixels = match img {
        DynamicImage::ImageLuma8(b) => Pixels::U8(b.into_raw()),
        DynamicImage::ImageLuma16(b) => Pixels::U16(b.into_raw()),
        DynamicImage::ImageRgb8(b) => Pixels::U8(b.into_raw().chunks_exact(3).map(pick8).collect()),
        DynamicImage::ImageRgba8(b) => Pixels::U8(
            b.into_raw()
                .chunks_exact(4)
                .map(|p| pick8(&p[..3]))
                .collect(),
        ),
        DynamicImage::ImageLumaA8(b) => {
            Pixels::U8(b.into_raw().chunks_exact(2).map(|p| p[0]).collect())
        }
        DynamicImage::ImageRgb16(b) => {
            Pixels::U16(b.into_raw().chunks_exact(3).map(pick16).collect())
        }
        DynamicImage::ImageRgba16(b) => Pixels::U16(
            b.into_raw()
                .chunks_exact(4)
                .map(|p| pick16(&p[..3]))
                .collect(),
        ),
        DynamicImage::ImageLumaA16(b) => {
            Pixels::U16(b.into_raw().chunks_exact(2).map(|p| p[0]).collect())
        }
        other => {
            return Err(format!(
                "{}: unsupported pixel type {:?} (8- or 16-bit gray or colour only)",
                path.display(),
                other.color()
            ));
        }
    };
    Ok(ReadFrame {
        width: dims.0,
        height: dims.1,
        pixels,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs_and_natural_order() {
        assert!(glob_match("*.bmp", "img_10.bmp") && !glob_match("*.bmp", "img.png"));
        assert!(glob_match("cap??_*.png", "cap01_x.png") && !glob_match("cap?_*", "cap01_x"));
        let mut v = vec!["f10.bmp", "f2.bmp", "f1.bmp", "e3.bmp"];
        v.sort_by_key(|n| natural_key(n));
        assert_eq!(v, ["e3.bmp", "f1.bmp", "f2.bmp", "f10.bmp"]);
    }
}
