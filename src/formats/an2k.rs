//! ANSI/NIST-ITL 1-2011 (Update 2015) transactions in Traditional encoding (Annex B): a writer
//! of a Type-1 transaction record and Type-14 variable-resolution friction ridge image records,
//! and a reader of any transaction made of tagged records (Types 1, 2, 9, 10, 13–22, 98, 99).
//!
//! A tagged record is `T.001:LEN` GS `T.002:IDC` GS … FS: fields `T.NNN:` value, separated by
//! GS (0x1D), subfields by RS (0x1E), information items by US (0x1F), the record ended by FS
//! (0x1C); LEN counts the whole record, its own digits and the FS included. The image field
//! (`T.999`) is last and binary. docs/outputs.md lists every field rollscan writes with its
//! clause. The reader checks every length against the file before it slices, and the transaction
//! against its own content field (1.003 CNT).

use super::finger::FingerPosition;
use thiserror::Error;

pub const FS: u8 = 0x1c;
pub const GS: u8 = 0x1d;
pub const RS: u8 = 0x1e;
pub const US: u8 = 0x1f;

/// Most records in a transaction rollscan reads (the standard allows 1 000 images of a type).
pub const MAX_RECORDS: usize = 10_000;
/// Largest transaction rollscan reads, bytes.
pub const MAX_BYTES: u64 = 512 * 1024 * 1024;

/// The version rollscan writes (1.002): ANSI/NIST-ITL 1-2011 Update 2015.
pub const VERSION: &str = "0502";

#[derive(Debug, Error)]
pub enum An2kError {
    #[error("byte {at}: {what}")]
    Malformed { at: usize, what: String },
    #[error("record {index} (Type-{kind}): {what}")]
    Record {
        index: usize,
        kind: u16,
        what: String,
    },
    #[error("{0}")]
    Content(String),
}

/// One field: its number and its value bytes (separators included; binary for `.999`).
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    pub tag: u16,
    pub value: Vec<u8>,
}

/// One tagged record: its type and its fields after the record header (x.001).
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    pub kind: u16,
    pub fields: Vec<Field>,
}

impl Record {
    pub fn new(kind: u16) -> Record {
        Record {
            kind,
            fields: Vec::new(),
        }
    }

    /// Appends a text field.
    pub fn text(mut self, tag: u16, value: impl AsRef<str>) -> Record {
        self.fields.push(Field {
            tag,
            value: value.as_ref().as_bytes().to_vec(),
        });
        self
    }

    pub fn get(&self, tag: u16) -> Option<&[u8]> {
        self.fields
            .iter()
            .find(|f| f.tag == tag)
            .map(|f| f.value.as_slice())
    }

    /// A text field's value as a string (Latin-1 bytes above 0x7F kept as their code points).
    pub fn string(&self, tag: u16) -> Option<String> {
        self.get(tag)
            .map(|b| b.iter().map(|&c| c as char).collect())
    }

    /// A field's subfields, each split into its information items.
    pub fn items(&self, tag: u16) -> Option<Vec<Vec<String>>> {
        let s = self.string(tag)?;
        Some(
            s.split(RS as char)
                .map(|sf| sf.split(US as char).map(str::to_string).collect())
                .collect(),
        )
    }

    /// The image designation character (x.002), for every record but Type-1.
    pub fn idc(&self) -> Option<u32> {
        self.string(2)?.parse().ok()
    }
}

fn digits(n: usize) -> usize {
    n.to_string().len()
}

/// Encodes records in Traditional encoding, each with its LEN (x.001) computed.
pub fn encode(records: &[Record]) -> Vec<u8> {
    let mut out = Vec::new();
    for r in records {
        let mut body = Vec::new();
        let mut fields: Vec<&Field> = r.fields.iter().filter(|f| f.tag != 1).collect();
        fields.sort_by_key(|f| f.tag);
        for f in fields {
            body.push(GS);
            body.extend_from_slice(format!("{}.{:03}:", r.kind, f.tag).as_bytes());
            body.extend_from_slice(&f.value);
        }
        body.push(FS);
        let head = format!("{}.001:", r.kind).len();
        let mut len = head + body.len();
        while head + digits(len) + body.len() != len {
            len = head + digits(len) + body.len();
        }
        out.extend_from_slice(format!("{}.001:{len}", r.kind).as_bytes());
        out.extend_from_slice(&body);
    }
    out
}

fn is_tagged(kind: u16) -> bool {
    matches!(kind, 1 | 2 | 9 | 10 | 13..=22 | 98 | 99)
}

/// Reads `T.NNN:` at `at`, returning (T, NNN, the offset after the colon).
fn tag_at(b: &[u8], at: usize) -> Result<(u16, u16, usize), An2kError> {
    let bad = |what: String| An2kError::Malformed { at, what };
    let dot = b[at..]
        .iter()
        .take(4)
        .position(|&c| c == b'.')
        .ok_or_else(|| bad("a field tag (T.NNN:) expected".into()))?;
    let colon = b[at + dot..]
        .iter()
        .take(11)
        .position(|&c| c == b':')
        .ok_or_else(|| bad("a field tag (T.NNN:) expected".into()))?;
    let num = |s: &[u8]| -> Option<u16> {
        if s.is_empty() || !s.iter().all(u8::is_ascii_digit) {
            return None;
        }
        std::str::from_utf8(s).ok()?.parse().ok()
    };
    let kind =
        num(&b[at..at + dot]).ok_or_else(|| bad("a record type before '.' expected".into()))?;
    let tag = num(&b[at + dot + 1..at + dot + colon])
        .ok_or_else(|| bad("a field number after '.' expected".into()))?;
    Ok((kind, tag, at + dot + colon + 1))
}

/// Decodes a transaction of tagged records, checking each record's length, its fields' tags
/// and the whole against the Type-1 record's content field (1.003).
pub fn decode(b: &[u8]) -> Result<Vec<Record>, An2kError> {
    let mut records = Vec::new();
    let mut at = 0;
    while at < b.len() {
        if records.len() >= MAX_RECORDS {
            return Err(An2kError::Content(format!(
                "more than {MAX_RECORDS} records"
            )));
        }
        let (kind, tag, v) = tag_at(b, at)?;
        if tag != 1 {
            return Err(An2kError::Malformed {
                at,
                what: format!("a record starts with {kind}.{tag:03}, not its header {kind}.001"),
            });
        }
        if !is_tagged(kind) {
            return Err(An2kError::Content(format!(
                "record {} is Type-{kind}, a binary record rollscan does not read",
                records.len()
            )));
        }
        let end_len = b[v..]
            .iter()
            .take(12)
            .position(|&c| c == GS || c == FS)
            .ok_or_else(|| An2kError::Malformed {
                at: v,
                what: "the record length is not followed by a separator".into(),
            })?;
        let len: usize = std::str::from_utf8(&b[v..v + end_len])
            .ok()
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| An2kError::Malformed {
                at: v,
                what: "the record length is not a number".into(),
            })?;
        if len < v + end_len + 1 - at || len > b.len() - at {
            return Err(An2kError::Malformed {
                at,
                what: format!(
                    "Type-{kind} record length {len} does not fit the {} bytes left",
                    b.len() - at
                ),
            });
        }
        let rec = &b[at..at + len];
        if rec[len - 1] != FS {
            return Err(An2kError::Malformed {
                at: at + len - 1,
                what: format!("Type-{kind} record of {len} bytes does not end with FS"),
            });
        }
        let mut fields = Vec::new();
        let mut p = v + end_len - at; // within rec
        let last = len - 1;
        while p < last {
            if rec[p] != GS {
                return Err(An2kError::Malformed {
                    at: at + p,
                    what: "a field does not end with GS or FS".into(),
                });
            }
            p += 1;
            let (k, t, vs) = tag_at(rec, p).map_err(|e| match e {
                An2kError::Malformed { at: a, what } => An2kError::Malformed { at: at + a, what },
                e => e,
            })?;
            if k != kind {
                return Err(An2kError::Malformed {
                    at: at + p,
                    what: format!("field {k}.{t:03} inside a Type-{kind} record"),
                });
            }
            let ve = if t == 999 {
                last
            } else {
                vs + rec[vs..last]
                    .iter()
                    .position(|&c| c == GS)
                    .unwrap_or(last - vs)
            };
            if fields.iter().any(|f: &Field| f.tag == t) || t == 1 {
                return Err(An2kError::Malformed {
                    at: at + p,
                    what: format!("field {kind}.{t:03} appears twice"),
                });
            }
            fields.push(Field {
                tag: t,
                value: rec[vs..ve].to_vec(),
            });
            p = ve;
        }
        records.push(Record { kind, fields });
        at += len;
    }
    check_content(&records)?;
    Ok(records)
}

/// The transaction holds what its Type-1 record's CNT (1.003) says, in order.
fn check_content(records: &[Record]) -> Result<(), An2kError> {
    let first = records
        .first()
        .ok_or_else(|| An2kError::Content("an empty file".into()))?;
    if first.kind != 1 {
        return Err(An2kError::Content(format!(
            "the first record is Type-{}, not the Type-1 transaction record",
            first.kind
        )));
    }
    let cnt = first
        .items(3)
        .ok_or_else(|| An2kError::Content("the Type-1 record has no CNT (1.003)".into()))?;
    let count: usize = cnt
        .first()
        .and_then(|s| s.get(1))
        .and_then(|n| n.parse().ok())
        .ok_or_else(|| An2kError::Content("1.003 CNT's first subfield is not 1␟count".into()))?;
    if count != records.len() - 1 || cnt.len() != records.len() {
        return Err(An2kError::Content(format!(
            "1.003 CNT lists {count} records after Type-1 ({} subfields), the file holds {}",
            cnt.len() - 1,
            records.len() - 1
        )));
    }
    for (i, (sf, r)) in cnt.iter().zip(records).enumerate().skip(1) {
        let kind: Option<u16> = sf.first().and_then(|k| k.parse().ok());
        let idc: Option<u32> = sf.get(1).and_then(|k| k.parse().ok());
        if kind != Some(r.kind) || idc != r.idc() {
            return Err(An2kError::Record {
                index: i,
                kind: r.kind,
                what: format!(
                    "1.003 CNT says Type-{} IDC {}, the record is Type-{} IDC {}",
                    sf.first().map(String::as_str).unwrap_or("?"),
                    sf.get(1).map(String::as_str).unwrap_or("?"),
                    r.kind,
                    r.idc().map(|i| i.to_string()).unwrap_or("?".into())
                ),
            });
        }
    }
    Ok(())
}

/// The image compression labels of Type-14 (CGA, 14.011; ANSI/NIST-ITL 1-2011 Table 15).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Compression {
    Wsq,
    Png,
    None,
}

impl Compression {
    pub fn label(self) -> &'static str {
        match self {
            Compression::Wsq => "WSQ20",
            Compression::Png => "PNG",
            Compression::None => "NONE",
        }
    }
}

/// The transaction's header (Type-1 fields).
#[derive(Clone, Debug)]
pub struct TransactionInfo {
    /// 1.004 TOT: the type of transaction, as the receiving agency defines it.
    pub tot: String,
    /// 1.007 DAI and 1.008 ORI: destination and originating agency identifiers.
    pub dai: String,
    pub ori: String,
    /// 1.009 TCN: this transaction's control number.
    pub tcn: String,
    /// 1.005 DAT and 1.014 GMT: (year, month, day, hour, minute, second), UTC.
    pub utc: (i64, u32, u32, u32, u32, u32),
    /// 1.011 NSR / 1.012 NTR: the scanning and transmitting resolution, pixels per inch.
    pub ppi: f64,
    /// 1.013 DOM: domain name and version (the implementation's).
    pub domain: (String, String),
}

/// One Type-14 image.
#[derive(Clone, Debug)]
pub struct FingerImage<'a> {
    pub idc: u32,
    /// 14.003 IMP.
    pub impression: u8,
    /// 14.013 FGP.
    pub finger: FingerPosition,
    /// 14.004 SRC: the agency that captured the image.
    pub source_agency: String,
    pub width: u32,
    pub height: u32,
    pub ppi: f64,
    pub compression: Compression,
    pub data: &'a [u8],
    /// 14.904 MMS: make, model, serial number of the capture device.
    pub device: (String, String, String),
    /// 14.020 COM.
    pub comment: Option<String>,
}

/// Items of one subfield joined with US.
fn items(v: &[&str]) -> String {
    v.join(&(US as char).to_string())
}

/// A transaction of one Type-1 and one Type-14 record per image.
pub fn transaction(info: &TransactionInfo, images: &[FingerImage]) -> Vec<u8> {
    let (y, mo, d, h, mi, s) = info.utc;
    let date = format!("{y:04}{mo:02}{d:02}");
    let res = format!("{:05.2}", info.ppi / 25.4);
    let mut cnt = vec![items(&["1", &images.len().to_string()])];
    for im in images {
        cnt.push(items(&["14", &im.idc.to_string()]));
    }
    let mut records = vec![
        Record::new(1)
            .text(2, VERSION)
            .text(3, cnt.join(&(RS as char).to_string()))
            .text(4, &info.tot)
            .text(5, &date)
            .text(7, &info.dai)
            .text(8, &info.ori)
            .text(9, &info.tcn)
            .text(11, &res)
            .text(12, &res)
            .text(13, items(&[&info.domain.0, &info.domain.1]))
            .text(14, format!("{date}{h:02}{mi:02}{s:02}Z")),
    ];
    for im in images {
        let ppi = im.ppi.round() as u32;
        let mut r = Record::new(14)
            .text(2, im.idc.to_string())
            .text(3, im.impression.to_string())
            .text(4, &im.source_agency)
            .text(5, &date)
            .text(6, im.width.to_string())
            .text(7, im.height.to_string())
            .text(8, "1") // SLC: pixels per inch
            .text(9, ppi.to_string())
            .text(10, ppi.to_string())
            .text(11, im.compression.label())
            .text(12, "8")
            .text(13, im.finger.code().to_string())
            .text(16, ppi.to_string())
            .text(17, ppi.to_string());
        if let Some(c) = &im.comment {
            r = r.text(20, c);
        }
        r = r.text(904, items(&[&im.device.0, &im.device.1, &im.device.2]));
        r.fields.push(Field {
            tag: 999,
            value: im.data.to_vec(),
        });
        records.push(r);
    }
    encode(&records)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_are_self_consistent_across_digit_boundaries() {
        for n in [0usize, 80, 85, 86, 90, 990, 995, 1000] {
            let r = Record::new(2).text(2, "1").text(3, "x".repeat(n));
            let b = encode(&[r]);
            let s = String::from_utf8_lossy(&b);
            let len: usize = s[6..s.find(GS as char).unwrap()].parse().unwrap();
            assert_eq!(len, b.len(), "{n}");
        }
    }

    #[test]
    fn a_binary_image_with_separator_bytes_round_trips() {
        let data: Vec<u8> = (0..=255u8).cycle().take(3000).collect();
        let info = TransactionInfo {
            tot: "TEST".into(),
            dai: "DAI".into(),
            ori: "ORI".into(),
            tcn: "T1".into(),
            utc: (2026, 12, 21, 10, 11, 12),
            ppi: 500.0,
            domain: ("ROLLSCAN".into(), "1".into()),
        };
        let im = FingerImage {
            idc: 1,
            impression: 25,
            finger: FingerPosition::LeftRing,
            source_agency: "SRC".into(),
            width: 60,
            height: 50,
            ppi: 500.0,
            compression: Compression::None,
            data: &data,
            device: ("A".into(), "B".into(), "C".into()),
            comment: None,
        };
        let b = transaction(&info, &[im.clone(), FingerImage { idc: 2, ..im }]);
        let r = decode(&b).unwrap();
        assert_eq!(r.len(), 3);
        assert_eq!(r[2].get(999).unwrap(), &data[..]);
        assert_eq!(r[1].string(13).unwrap(), "9");
        assert_eq!(r[0].string(11).unwrap(), "19.69");
        // A cut anywhere is refused, never a panic.
        for cut in [1, 10, 100, b.len() / 2, b.len() - 1] {
            assert!(decode(&b[..cut]).is_err(), "cut at {cut}");
        }
    }
}
