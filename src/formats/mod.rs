//! The fingerprint formats AFIS systems take (docs/outputs.md): WSQ images ([`wsq`]),
//! ANSI/NIST-ITL transactions ([`an2k`]), ISO/IEC 19794-4 finger image records ([`iso19794`]),
//! and the finger positions and impression types they label images with ([`finger`]).

pub mod an2k;
pub mod finger;
pub mod iso19794;
pub mod wsq;

use anyhow::{Context, Result, bail};
use std::path::Path;

/// Resolutions `rollscan wsq` records, pixels per inch (a PNG's pHYs outside it is ignored).
pub const PPI_RANGE: std::ops::RangeInclusive<u32> = 1..=10_000;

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
        if !PPI_RANGE.contains(&ppi) {
            bail!(
                "--ppi {ppi} is outside {} … {}",
                PPI_RANGE.start(),
                PPI_RANGE.end()
            );
        }
        // The PNG's own resolution when it has a plausible one.
        let ppi = png
            .pixels_per_metre
            .map(|m| (m as f64 * 0.0254).round() as u32)
            .filter(|p| PPI_RANGE.contains(p))
            .unwrap_or(ppi);
        wsq::encode(&png.samples8, png.width, png.height, ppi, bitrate, None)
            .with_context(|| format!("{}", input.display()))?
    };
    crate::output::write_atomic(out, &encoded).with_context(|| format!("writing {}", out.display()))
}

use crate::config::{OutputFormat, RecordCompression, RecordParams};
use finger::FingerPosition;

/// What a record says about the scan besides the image.
pub struct Labels<'a> {
    /// The scan id (the transaction control number, 1.009).
    pub scan_id: &'a str,
    pub finger: FingerPosition,
    /// Capture time, UTC: (year, month, day, hour, minute, second).
    pub utc: (i64, u32, u32, u32, u32, u32),
    pub records: &'a RecordParams,
}

/// The print as the records take it: 8-bit gray, at least 256 pixels each way (WSQ's smallest
/// image; a smaller print is padded with white at the right and bottom, so its pixels keep their
/// coordinates).
pub struct RecordImage {
    pub width: u32,
    pub height: u32,
    pub ppi: f64,
    pub gray: Vec<u8>,
}

impl RecordImage {
    pub fn of(width: u32, height: u32, ppi: f64, gray: &[u8]) -> RecordImage {
        let (w, h) = (
            width.max(wsq::MIN_ENCODE_SIDE),
            height.max(wsq::MIN_ENCODE_SIDE),
        );
        let mut out = vec![255u8; w as usize * h as usize];
        for (r, row) in gray.chunks_exact(width as usize).enumerate() {
            out[r * w as usize..][..width as usize].copy_from_slice(row);
        }
        RecordImage {
            width: w,
            height: h,
            ppi,
            gray: out,
        }
    }
}

/// The print's record files the formats ask for (all but print.png and the mesh, which the
/// caller writes): (file name, bytes).
pub fn record_files(
    img: &RecordImage,
    labels: &Labels,
    formats: &[OutputFormat],
) -> Result<Vec<(&'static str, Vec<u8>)>> {
    let rp = labels.records;
    let ppi = img.ppi.round() as u32;
    // The ISO record's line lengths and rates are 16-bit.
    if img.width > u16::MAX as u32 || img.height > u16::MAX as u32 || ppi > u16::MAX as u32 {
        bail!(
            "a {} × {} print at {ppi} ppi does not fit the records' 16-bit fields",
            img.width,
            img.height
        );
    }
    let wanted = |f| formats.contains(&f);
    let needs_wsq = wanted(OutputFormat::Wsq)
        || (rp.compression == RecordCompression::Wsq
            && (wanted(OutputFormat::An2k) || wanted(OutputFormat::Iso19794_4)));
    let comment = format!(
        "rollscan {} scan {} finger {} (FGP {})",
        env!("CARGO_PKG_VERSION"),
        labels.scan_id,
        labels.finger,
        labels.finger.code()
    );
    let wsq_bytes = if needs_wsq {
        Some(
            wsq::encode(
                &img.gray,
                img.width,
                img.height,
                ppi,
                rp.wsq_bitrate as f32,
                Some(&comment),
            )
            .context("encoding the print as WSQ")?,
        )
    } else {
        None
    };
    let records = wanted(OutputFormat::An2k) || wanted(OutputFormat::Iso19794_4);
    let (record_image, an2k_cga, iso_code) = match (rp.compression, &wsq_bytes) {
        _ if !records => (
            Vec::new(),
            an2k::Compression::None,
            iso19794::Compression::Uncompressed,
        ),
        (RecordCompression::Wsq, Some(b)) => (
            b.clone(),
            an2k::Compression::Wsq,
            iso19794::Compression::Wsq,
        ),
        _ => (
            crate::output::png_gray8(img.width, img.height, &img.gray, Some(img.ppi)),
            an2k::Compression::Png,
            iso19794::Compression::Png,
        ),
    };
    let mut files = Vec::new();
    if let (true, Some(b)) = (wanted(OutputFormat::Wsq), &wsq_bytes) {
        files.push(("print.wsq", b.clone()));
    }
    if wanted(OutputFormat::An2k) {
        let info = an2k::TransactionInfo {
            tot: rp.transaction_type.clone(),
            dai: rp.destination_agency.clone(),
            ori: rp.originating_agency.clone(),
            tcn: labels.scan_id.to_string(),
            utc: labels.utc,
            ppi: img.ppi,
            domain: ("ROLLSCAN".into(), env!("CARGO_PKG_VERSION").into()),
        };
        let image = an2k::FingerImage {
            idc: 1,
            impression: rp.impression,
            finger: labels.finger,
            source_agency: rp.source_agency.clone(),
            width: img.width,
            height: img.height,
            ppi: img.ppi,
            compression: an2k_cga,
            data: &record_image,
            device: (
                rp.device_make.clone(),
                rp.device_model.clone(),
                rp.device_serial.clone(),
            ),
            comment: Some(comment.clone()),
        };
        files.push(("print.an2", an2k::transaction(&info, &[image])));
    }
    if wanted(OutputFormat::Iso19794_4) {
        let (y, mo, d, h, mi, s) = labels.utc;
        let rep = iso19794::Representation {
            captured: (y as u16, mo as u8, d as u8, h as u8, mi as u8, s as u8, 0),
            device_technology: rp.device_technology,
            vendor_id: rp.vendor_id,
            device_type_id: rp.device_type_id,
            quality: Vec::new(),
            finger: labels.finger,
            number: 0,
            ppi: ppi as u16,
            compression: iso_code,
            impression: rp.impression,
            width: img.width as u16,
            height: img.height as u16,
            data: record_image.clone(),
        };
        files.push((
            "print.fir",
            iso19794::encode(&[rep]).map_err(|e| anyhow::anyhow!("the ISO record: {e}"))?,
        ));
    }
    Ok(files)
}
