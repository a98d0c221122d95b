//! ISO/IEC 19794-4:2011 finger image data records (binary, big-endian): a writer and a reader.
//!
//! Layout (docs/outputs.md gives each field with its clause):
//! - general header, 16 bytes: format identifier `FIR\0`, version `020\0`, record length (u32),
//!   number of finger representations (u16), certification flag (u8, 0: no certification
//!   blocks), number of distinct finger positions (u8);
//! - per representation: its length (u32, header and image), capture date and time (year u16,
//!   month, day, hour, minute, second u8, millisecond u16), capture device technology (u8),
//!   vendor and type identifiers (u16 each), quality blocks (a count u8 and 5 bytes each),
//!   finger position (u8), representation number (u8), scale units (u8, 1 = pixels per inch),
//!   horizontal and vertical scan sampling rate (u16 each), horizontal and vertical image
//!   sampling rate (u16 each), bit depth (u8), compression algorithm (u8: 0 uncompressed, 2
//!   WSQ, 6 PNG), impression type (u8), line length and number of lines (u16 each), image data
//!   length (u32), the image data.

use super::finger::FingerPosition;
use thiserror::Error;

pub const FORMAT_ID: &[u8; 4] = b"FIR\0";
pub const VERSION: &[u8; 4] = b"020\0";
const GENERAL_HEADER: usize = 16;
/// Bytes of a representation header with no quality blocks, up to the image data.
const REPRESENTATION_HEADER: usize = 4 + 9 + 1 + 2 + 2 + 1 + 1 + 1 + 1 + 8 + 1 + 1 + 1 + 4 + 4;
/// Most representations rollscan reads in a record.
pub const MAX_REPRESENTATIONS: usize = 256;

#[derive(Debug, Error)]
pub enum IsoError {
    #[error("byte {at}: {what}")]
    Malformed { at: usize, what: String },
    #[error("truncated: {0} bytes, the record says {1}")]
    Truncated(usize, usize),
}

/// The compression codes of the representation header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    Uncompressed,
    Wsq,
    Png,
}

impl Compression {
    pub fn code(self) -> u8 {
        match self {
            Compression::Uncompressed => 0,
            Compression::Wsq => 2,
            Compression::Png => 6,
        }
    }

    pub fn from_code(c: u8) -> Option<Compression> {
        match c {
            0 => Some(Compression::Uncompressed),
            2 => Some(Compression::Wsq),
            6 => Some(Compression::Png),
            _ => None,
        }
    }
}

/// One finger representation.
#[derive(Clone, Debug, PartialEq)]
pub struct Representation {
    /// (year, month, day, hour, minute, second, millisecond), UTC.
    pub captured: (u16, u8, u8, u8, u8, u8, u16),
    pub device_technology: u8,
    pub vendor_id: u16,
    pub device_type_id: u16,
    /// Quality blocks: (score 0–100 or 255, algorithm vendor id, algorithm id).
    pub quality: Vec<(u8, u16, u16)>,
    pub finger: FingerPosition,
    pub number: u8,
    /// Sampling rate in pixels per inch (scan and image: rollscan's prints are rendered at
    /// the rate they are transmitted at).
    pub ppi: u16,
    pub compression: Compression,
    pub impression: u8,
    pub width: u16,
    pub height: u16,
    pub data: Vec<u8>,
}

/// Encodes a record of the representations.
pub fn encode(reps: &[Representation]) -> Result<Vec<u8>, String> {
    if reps.is_empty() || reps.len() > MAX_REPRESENTATIONS {
        return Err(format!(
            "{} representations (1 … {MAX_REPRESENTATIONS})",
            reps.len()
        ));
    }
    let mut body = Vec::new();
    for r in reps {
        let len = REPRESENTATION_HEADER + 5 * r.quality.len() + r.data.len();
        if r.quality.len() > 255 || len > u32::MAX as usize {
            return Err("a representation too large for its length field".into());
        }
        body.extend_from_slice(&(len as u32).to_be_bytes());
        let (y, mo, d, h, mi, s, ms) = r.captured;
        body.extend_from_slice(&y.to_be_bytes());
        body.extend_from_slice(&[mo, d, h, mi, s]);
        body.extend_from_slice(&ms.to_be_bytes());
        body.push(r.device_technology);
        body.extend_from_slice(&r.vendor_id.to_be_bytes());
        body.extend_from_slice(&r.device_type_id.to_be_bytes());
        body.push(r.quality.len() as u8);
        for &(score, vendor, alg) in &r.quality {
            body.push(score);
            body.extend_from_slice(&vendor.to_be_bytes());
            body.extend_from_slice(&alg.to_be_bytes());
        }
        body.push(r.finger.code());
        body.push(r.number);
        body.push(1); // scale units: pixels per inch
        for _ in 0..4 {
            body.extend_from_slice(&r.ppi.to_be_bytes());
        }
        body.push(8);
        body.push(r.compression.code());
        body.push(r.impression);
        body.extend_from_slice(&r.width.to_be_bytes());
        body.extend_from_slice(&r.height.to_be_bytes());
        body.extend_from_slice(&(r.data.len() as u32).to_be_bytes());
        body.extend_from_slice(&r.data);
    }
    let total = GENERAL_HEADER + body.len();
    if total > u32::MAX as usize {
        return Err("the record is too large for its length field".into());
    }
    let mut distinct: Vec<u8> = reps.iter().map(|r| r.finger.code()).collect();
    distinct.sort_unstable();
    distinct.dedup();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(FORMAT_ID);
    out.extend_from_slice(VERSION);
    out.extend_from_slice(&(total as u32).to_be_bytes());
    out.extend_from_slice(&(reps.len() as u16).to_be_bytes());
    out.push(0);
    out.push(distinct.len() as u8);
    out.extend_from_slice(&body);
    Ok(out)
}

struct Cur<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Cur<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], IsoError> {
        if self.b.len() - self.at < n {
            return Err(IsoError::Malformed {
                at: self.at,
                what: format!("{n} bytes needed, {} left", self.b.len() - self.at),
            });
        }
        self.at += n;
        Ok(&self.b[self.at - n..self.at])
    }
    fn u8(&mut self) -> Result<u8, IsoError> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> Result<u16, IsoError> {
        let b = self.take(2)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> Result<u32, IsoError> {
        let b = self.take(4)?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn bad(&self, at: usize, what: String) -> IsoError {
        IsoError::Malformed { at, what }
    }
}

/// Decodes a record, checking the identifiers, every length against the bytes and each code
/// against its table.
pub fn decode(b: &[u8]) -> Result<Vec<Representation>, IsoError> {
    let mut c = Cur { b, at: 0 };
    if c.take(4)? != FORMAT_ID {
        return Err(c.bad(0, "not a finger image record (no \"FIR\\0\")".into()));
    }
    let v = c.take(4)?;
    if v != VERSION {
        return Err(c.bad(
            4,
            format!(
                "version {:?}; rollscan reads ISO/IEC 19794-4:2011 (\"020\")",
                String::from_utf8_lossy(&v[..3])
            ),
        ));
    }
    let total = c.u32()? as usize;
    if total != b.len() {
        return Err(if total > b.len() {
            IsoError::Truncated(b.len(), total)
        } else {
            c.bad(
                8,
                format!("record length {total}, the file holds {}", b.len()),
            )
        });
    }
    let n = c.u16()? as usize;
    if n == 0 || n > MAX_REPRESENTATIONS {
        return Err(c.bad(
            12,
            format!("{n} representations (1 … {MAX_REPRESENTATIONS})"),
        ));
    }
    let cert = c.u8()?;
    if cert != 0 {
        return Err(c.bad(14, "certification blocks are not supported".into()));
    }
    let distinct = c.u8()?;
    let mut reps = Vec::with_capacity(n);
    for i in 0..n {
        let start = c.at;
        let len = c.u32()? as usize;
        if len < REPRESENTATION_HEADER || len > b.len() - start {
            return Err(c.bad(
                start,
                format!("representation {i}: length {len} does not fit the record"),
            ));
        }
        let captured = (
            c.u16()?,
            c.u8()?,
            c.u8()?,
            c.u8()?,
            c.u8()?,
            c.u8()?,
            c.u16()?,
        );
        let device_technology = c.u8()?;
        let vendor_id = c.u16()?;
        let device_type_id = c.u16()?;
        let nq = c.u8()? as usize;
        let mut quality = Vec::with_capacity(nq);
        for _ in 0..nq {
            quality.push((c.u8()?, c.u16()?, c.u16()?));
        }
        let at = c.at;
        let fgp = c.u8()?;
        let finger = FingerPosition::from_code(fgp).ok_or_else(|| {
            c.bad(
                at,
                format!("finger position {fgp} is not a finger (0 … 10)"),
            )
        })?;
        let number = c.u8()?;
        let at = c.at;
        let scale = c.u8()?;
        if scale != 1 {
            return Err(c.bad(at, format!("scale units {scale}; rollscan reads 1 (ppi)")));
        }
        let rates = [c.u16()?, c.u16()?, c.u16()?, c.u16()?];
        let at = c.at;
        let depth = c.u8()?;
        if depth != 8 {
            return Err(c.bad(at, format!("bit depth {depth}; rollscan reads 8")));
        }
        let at = c.at;
        let code = c.u8()?;
        let compression = Compression::from_code(code)
            .ok_or_else(|| c.bad(at, format!("compression {code}; rollscan reads 0, 2, 6")))?;
        let impression = c.u8()?;
        let width = c.u16()?;
        let height = c.u16()?;
        let at = c.at;
        let dl = c.u32()? as usize;
        if start + len != c.at + dl {
            return Err(c.bad(
                at,
                format!("image data length {dl} disagrees with the representation length {len}"),
            ));
        }
        let data = c.take(dl)?.to_vec();
        if compression == Compression::Uncompressed && dl != width as usize * height as usize {
            return Err(c.bad(
                at,
                format!("{dl} bytes of uncompressed data for {width} × {height}"),
            ));
        }
        reps.push(Representation {
            captured,
            device_technology,
            vendor_id,
            device_type_id,
            quality,
            finger,
            number,
            ppi: rates[2],
            compression,
            impression,
            width,
            height,
            data,
        });
    }
    let mut d: Vec<u8> = reps.iter().map(|r| r.finger.code()).collect();
    d.sort_unstable();
    d.dedup();
    if d.len() != distinct as usize {
        return Err(c.bad(
            15,
            format!(
                "{distinct} distinct finger positions declared, {} present",
                d.len()
            ),
        ));
    }
    Ok(reps)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_record_round_trips_and_every_cut_is_refused() {
        let r = Representation {
            captured: (2026, 12, 21, 18, 5, 9, 250),
            device_technology: 0,
            vendor_id: 0,
            device_type_id: 0,
            quality: vec![(255, 0, 0)],
            finger: FingerPosition::RightIndex,
            number: 0,
            ppi: 500,
            compression: Compression::Uncompressed,
            impression: 25,
            width: 4,
            height: 3,
            data: (0..12).collect(),
        };
        let b = encode(std::slice::from_ref(&r)).unwrap();
        assert_eq!(&b[..8], b"FIR\x00020\x00");
        assert_eq!(
            u32::from_be_bytes(b[8..12].try_into().unwrap()) as usize,
            b.len()
        );
        assert_eq!(decode(&b).unwrap(), vec![r]);
        for cut in 0..b.len() {
            assert!(decode(&b[..cut]).is_err(), "cut at {cut}");
        }
    }
}
