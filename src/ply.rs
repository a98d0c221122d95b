//! PLY point clouds: writing (binary little-endian or ASCII) and reading any common variant.
//!
//! The reader takes what other scanners and tools write: `ascii`, `binary_little_endian` and
//! `binary_big_endian`; vertex properties of any scalar type in any order (only `x y z` are
//! required; `nx ny nz` and `red green blue` are kept when present); other elements after the
//! vertices (faces) are ignored. Malformed or truncated files are errors that say what and where.

use crate::types::PointCloud;
use std::io::Write;

/// PLY encodings rollscan writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PlyEncoding {
    Binary,
    Ascii,
}

/// Encodes a cloud as PLY with normals and colours when present.
pub fn ply_bytes(cloud: &PointCloud, encoding: PlyEncoding) -> Vec<u8> {
    ply_bytes_with(cloud, encoding, &[])
}

/// [`ply_bytes`] with extra per-vertex float properties after the others (name, one value per
/// point; a property of another length is left out).
pub fn ply_bytes_with(
    cloud: &PointCloud,
    encoding: PlyEncoding,
    extra: &[(&str, &[f32])],
) -> Vec<u8> {
    let columns: Vec<(&str, &[f32])> = extra
        .iter()
        .copied()
        .filter(|e| e.1.len() == cloud.len())
        .collect();
    let values: Vec<_> = columns.iter().map(|&(_, v)| move |i: usize| v[i]).collect();
    let extra: Vec<Column> = columns
        .iter()
        .zip(&values)
        .map(|(&(name, _), v)| (name, v as &(dyn Fn(usize) -> f32 + Sync)))
        .collect();
    let mut out = Vec::with_capacity(cloud.len() * 27 + 300);
    // Writing into a Vec cannot fail.
    let _ = write_ply_with(&mut out, cloud, encoding, &extra);
    out
}

/// An extra per-vertex float property for [`write_ply_with`]: its name and the value of point
/// `i`, for every `i` below the cloud's length (computed as the records are encoded, so a
/// derived column is never held whole).
pub type Column<'a> = (&'a str, &'a (dyn Fn(usize) -> f32 + Sync));

/// Points per block of the binary writer: encoded in parallel into a reused buffer (~1 MB for a
/// scan's records) and written, so a scan's 26 MB cloud is never held whole a second time.
const BLOCK_POINTS: usize = 32 * 1024;

/// Writes [`ply_bytes_with`]'s bytes to `w`, the binary records block by block; the extra
/// properties' values come from their [`Column`]s.
pub fn write_ply_with(
    w: &mut impl Write,
    cloud: &PointCloud,
    encoding: PlyEncoding,
    extra: &[Column],
) -> std::io::Result<()> {
    let fmt = match encoding {
        PlyEncoding::Binary => "binary_little_endian",
        PlyEncoding::Ascii => "ascii",
    };
    let normals = cloud.normals.as_ref().filter(|n| n.len() == cloud.len());
    let colors = cloud.colors.as_ref().filter(|c| c.len() == cloud.len());
    let mut header = format!(
        "ply\nformat {fmt} 1.0\ncomment rollscan {} point cloud, units mm\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n",
        env!("CARGO_PKG_VERSION"),
        cloud.len()
    );
    if normals.is_some() {
        header.push_str("property float nx\nproperty float ny\nproperty float nz\n");
    }
    if colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    for (name, _) in extra {
        header.push_str(&format!("property float {name}\n"));
    }
    header.push_str("end_header\n");
    w.write_all(header.as_bytes())?;
    if encoding == PlyEncoding::Ascii {
        let mut out = Vec::new();
        append_records(&mut out, encoding, cloud, normals, colors, extra);
        return w.write_all(&out);
    }
    // Fixed-size records at fixed offsets, filled in parallel: the same bytes as appending them
    // in turn (the unit test compares).
    use rayon::prelude::*;
    let rec =
        12 + 12 * normals.is_some() as usize + 3 * colors.is_some() as usize + 4 * extra.len();
    let mut buf = vec![0u8; rec * BLOCK_POINTS.min(cloud.len())];
    for first in (0..cloud.len()).step_by(BLOCK_POINTS) {
        let n = BLOCK_POINTS.min(cloud.len() - first);
        buf[..rec * n]
            .par_chunks_mut(rec)
            .enumerate()
            .for_each(|(k, r)| {
                let i = first + k;
                let mut o = 0;
                let mut put = |b: &[u8]| {
                    r[o..o + b.len()].copy_from_slice(b);
                    o += b.len();
                };
                cloud.points[i].iter().for_each(|v| put(&v.to_le_bytes()));
                if let Some(n) = normals {
                    n[i].iter().for_each(|v| put(&v.to_le_bytes()));
                }
                if let Some(c) = colors {
                    put(&c[i]);
                }
                for (_, v) in extra {
                    put(&v(i).to_le_bytes());
                }
            });
        w.write_all(&buf[..rec * n])?;
    }
    Ok(())
}

/// The vertex records one after the other (the ASCII writer, and the binary one's definition).
fn append_records(
    out: &mut Vec<u8>,
    encoding: PlyEncoding,
    cloud: &PointCloud,
    normals: Option<&Vec<[f32; 3]>>,
    colors: Option<&Vec<[u8; 3]>>,
    extra: &[Column],
) {
    for (i, p) in cloud.points.iter().enumerate() {
        match encoding {
            PlyEncoding::Binary => {
                p.iter()
                    .for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
                if let Some(n) = normals {
                    n[i].iter()
                        .for_each(|v| out.extend_from_slice(&v.to_le_bytes()));
                }
                if let Some(c) = colors {
                    out.extend_from_slice(&c[i]);
                }
                for (_, v) in extra {
                    out.extend_from_slice(&v(i).to_le_bytes());
                }
            }
            PlyEncoding::Ascii => {
                // Writing into a Vec cannot fail.
                let _ = write!(out, "{} {} {}", p[0], p[1], p[2]);
                if let Some(n) = normals {
                    let _ = write!(out, " {} {} {}", n[i][0], n[i][1], n[i][2]);
                }
                if let Some(c) = colors {
                    let _ = write!(out, " {} {} {}", c[i][0], c[i][1], c[i][2]);
                }
                for (_, v) in extra {
                    let _ = write!(out, " {}", v(i));
                }
                out.push(b'\n');
            }
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Scalar> {
        Some(match s {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn read(self, b: &[u8], little: bool) -> f64 {
        macro_rules! get {
            ($t:ty, $n:expr) => {{
                let a: [u8; $n] = b[..$n].try_into().unwrap();
                (if little {
                    <$t>::from_le_bytes(a)
                } else {
                    <$t>::from_be_bytes(a)
                }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => get!(i16, 2),
            Scalar::U16 => get!(u16, 2),
            Scalar::I32 => get!(i32, 4),
            Scalar::U32 => get!(u32, 4),
            Scalar::F32 => get!(f32, 4),
            Scalar::F64 => get!(f64, 8),
        }
    }
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    Binary { little: bool },
}

/// Parses PLY bytes into a cloud; the error says what is wrong (the caller adds the file name).
pub fn read_ply(bytes: &[u8]) -> Result<PointCloud, String> {
    read_ply_with(bytes, &[]).map(|(c, _)| c)
}

/// [`read_ply`], also returning the named extra vertex properties (each one value per point;
/// a name the file lacks is an error).
pub fn read_ply_with(bytes: &[u8], extra: &[&str]) -> Result<(PointCloud, Vec<Vec<f32>>), String> {
    use crate::limits::{MAX_PLY_HEADER_BYTES, MAX_PLY_VERTICES};
    let head = &bytes[..bytes.len().min(MAX_PLY_HEADER_BYTES)];
    let end = find(head, b"end_header").ok_or_else(|| {
        format!(
            "no end_header in the first {MAX_PLY_HEADER_BYTES} bytes: not a PLY file or a \
             truncated header"
        )
    })?;
    let mut body = end + b"end_header".len();
    // The header line ends with \n or \r\n.
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) != Some(&b'\n') {
        return Err("end_header is not followed by a newline".into());
    }
    body += 1;
    let header = std::str::from_utf8(&bytes[..end]).map_err(|_| "header is not text")?;
    let mut lines = header.lines().map(str::trim);
    if lines.next() != Some("ply") {
        return Err("does not start with \"ply\"".into());
    }
    let mut format = None;
    let mut vertex_count = None;
    let mut props: Vec<(String, Scalar)> = Vec::new();
    let mut in_vertex = false;
    let mut seen_other_before_vertex = false;
    for (n, line) in lines.enumerate() {
        let lineno = n + 2;
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, v] => {
                if *v != "1.0" {
                    return Err(format!("line {lineno}: unsupported PLY version {v}"));
                }
                format = Some(match *f {
                    "ascii" => Format::Ascii,
                    "binary_little_endian" => Format::Binary { little: true },
                    "binary_big_endian" => Format::Binary { little: false },
                    other => return Err(format!("line {lineno}: unknown format {other:?}")),
                });
            }
            ["element", name, count] => {
                let count: usize = count
                    .parse()
                    .map_err(|_| format!("line {lineno}: bad element count {count:?}"))?;
                in_vertex = *name == "vertex";
                if in_vertex {
                    if vertex_count.is_some() {
                        return Err(format!("line {lineno}: a second vertex element"));
                    }
                    vertex_count = Some(count);
                } else if vertex_count.is_none() && count > 0 {
                    seen_other_before_vertex = true;
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err(format!(
                    "line {lineno}: list properties on vertices are not supported"
                ));
            }
            ["property", ty, name] if in_vertex => {
                let t = Scalar::parse(ty)
                    .ok_or_else(|| format!("line {lineno}: unknown property type {ty:?}"))?;
                props.push((name.to_string(), t));
            }
            ["property", ..] => {}
            _ => return Err(format!("line {lineno}: cannot parse header line {line:?}")),
        }
    }
    let format = format.ok_or("no format line")?;
    let n = vertex_count.ok_or("no vertex element")?;
    if seen_other_before_vertex {
        return Err("elements before the vertex element are not supported".into());
    }
    let col = |name: &str| props.iter().position(|(p, _)| p == name);
    let (ix, iy, iz) = match (col("x"), col("y"), col("z")) {
        (Some(x), Some(y), Some(z)) => (x, y, z),
        _ => return Err("vertices need x, y and z properties".into()),
    };
    let normal_cols = match (col("nx"), col("ny"), col("nz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let color_cols = match (col("red"), col("green"), col("blue")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };
    let extra_cols: Vec<usize> = extra
        .iter()
        .map(|e| col(e).ok_or_else(|| format!("no vertex property {e:?}")))
        .collect::<Result<_, _>>()?;
    let mut extra_out: Vec<Vec<f32>> = extra_cols.iter().map(|_| Vec::new()).collect();
    // The count is checked against the limit and against the file's real size before anything
    // is allocated for it: a binary vertex takes `stride` bytes, an ASCII one at least one
    // character and one separator per property.
    let data = &bytes[body..];
    let stride: usize = props.iter().map(|(_, t)| t.size()).sum();
    if n > MAX_PLY_VERTICES {
        return Err(format!(
            "{n} vertices, more than the limit of {MAX_PLY_VERTICES}"
        ));
    }
    let need = match format {
        Format::Binary { .. } => n * stride,
        Format::Ascii => n * 2 * props.len(),
    };
    if data.len() < need {
        return Err(format!(
            "truncated: {n} vertices need at least {need} bytes, the file has {} after its header",
            data.len()
        ));
    }
    let mut row = vec![0f64; props.len()];
    let mut cloud = PointCloud {
        points: Vec::with_capacity(n),
        normals: normal_cols.map(|_| Vec::with_capacity(n)),
        colors: color_cols.map(|_| Vec::with_capacity(n)),
        origin: None,
    };
    let mut text = match format {
        Format::Ascii => Some(
            std::str::from_utf8(data)
                .map_err(|_| "ASCII body is not text")?
                .lines(),
        ),
        Format::Binary { .. } => None,
    };
    for v in 0..n {
        match (&mut text, format) {
            (Some(lines), _) => {
                let line = loop {
                    match lines.next() {
                        Some(l) if l.trim().is_empty() => continue,
                        Some(l) => break l,
                        None => return Err(format!("truncated: {v} of {n} vertices")),
                    }
                };
                let mut it = line.split_whitespace();
                for (k, slot) in row.iter_mut().enumerate() {
                    let tok = it.next().ok_or_else(|| {
                        format!("vertex {v}: {} values, expected {}", k, props.len())
                    })?;
                    *slot = tok
                        .parse()
                        .map_err(|_| format!("vertex {v}: {tok:?} is not a number"))?;
                }
            }
            (None, Format::Binary { little }) => {
                let mut off = v * stride;
                for (slot, (_, t)) in row.iter_mut().zip(&props) {
                    *slot = t.read(&data[off..], little);
                    off += t.size();
                }
            }
            (None, Format::Ascii) => unreachable!("ASCII bodies always have a line iterator"),
        }
        cloud
            .points
            .push([row[ix] as f32, row[iy] as f32, row[iz] as f32]);
        if let (Some(c), Some(out)) = (normal_cols, cloud.normals.as_mut()) {
            out.push(c.map(|i| row[i] as f32));
        }
        if let (Some(c), Some(out)) = (color_cols, cloud.colors.as_mut()) {
            out.push(c.map(|i| row[i].clamp(0.0, 255.0) as u8));
        }
        for (&c, out) in extra_cols.iter().zip(&mut extra_out) {
            out.push(row[c] as f32);
        }
    }
    Ok((cloud, extra_out))
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud() -> PointCloud {
        PointCloud {
            points: vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.5], [-1.25, 0.0, 1e-3]],
            normals: Some(vec![[0.0, 0.0, 1.0]; 3]),
            colors: Some(vec![[9, 9, 9], [0, 128, 255], [1, 2, 3]]),
            origin: None,
        }
    }

    #[test]
    fn both_encodings_round_trip() {
        for enc in [PlyEncoding::Binary, PlyEncoding::Ascii] {
            let back = read_ply(&ply_bytes(&cloud(), enc)).unwrap();
            assert_eq!(back, cloud(), "{enc:?}");
        }
        let b = ply_bytes(&cloud(), PlyEncoding::Binary);
        let text = String::from_utf8_lossy(&b);
        let end = text.find("end_header\n").unwrap() + 11;
        assert_eq!(b.len() - end, 3 * (24 + 3));
    }

    /// The parallel binary writer against the records appended one after the other, for every
    /// combination of attributes, on a cloud large enough to be split across threads.
    #[test]
    fn binary_records_in_parallel_are_the_records_in_turn() {
        let n = 50_003;
        let f = |i: usize, k: usize| ((i * 7 + k * 13) % 1000) as f32 * 0.37 - 100.0;
        let full = PointCloud {
            points: (0..n).map(|i| [f(i, 0), f(i, 1), f(i, 2)]).collect(),
            normals: Some((0..n).map(|i| [f(i, 3), f(i, 4), f(i, 5)]).collect()),
            colors: Some((0..n).map(|i| [i as u8, (i >> 8) as u8, 7]).collect()),
            origin: None,
        };
        let (u, v): (Vec<f32>, Vec<f32>) = (0..n).map(|i| (f(i, 6), f(i, 7))).unzip();
        for mask in 0..8 {
            let mut c = full.clone();
            if mask & 1 == 0 {
                c.normals = None;
            }
            if mask & 2 == 0 {
                c.colors = None;
            }
            let extra: Vec<(&str, &[f32])> = if mask & 4 != 0 {
                vec![("print_u", &u), ("print_v", &v)]
            } else {
                Vec::new()
            };
            let got = ply_bytes_with(&c, PlyEncoding::Binary, &extra);
            let head = find(&got, b"end_header\n").unwrap() + 11;
            let mut want = got[..head].to_vec();
            let (fu, fv) = (|i: usize| u[i], |i: usize| v[i]);
            let refs: Vec<Column> = if mask & 4 != 0 {
                vec![("print_u", &fu), ("print_v", &fv)]
            } else {
                Vec::new()
            };
            append_records(
                &mut want,
                PlyEncoding::Binary,
                &c,
                c.normals.as_ref(),
                c.colors.as_ref(),
                &refs,
            );
            assert!(got == want, "attributes {mask:03b}");
        }
    }

    #[test]
    fn reads_other_tools_variants() {
        // Big-endian doubles, extra properties, CRLF header, a face element after the vertices.
        let mut b =
            b"ply\r\nformat binary_big_endian 1.0\r\nelement vertex 2\r\nproperty double x\r\n\
property float confidence\r\nproperty double y\r\nproperty double z\r\nelement face 0\r\n\
property list uchar int vertex_indices\r\nend_header\r\n"
                .to_vec();
        for (x, y, z) in [(1.5f64, -2.0f64, 3.0f64), (0.0, 0.5, -7.25)] {
            b.extend_from_slice(&x.to_be_bytes());
            b.extend_from_slice(&0.9f32.to_be_bytes());
            b.extend_from_slice(&y.to_be_bytes());
            b.extend_from_slice(&z.to_be_bytes());
        }
        let c = read_ply(&b).unwrap();
        assert_eq!(c.points, vec![[1.5, -2.0, 3.0], [0.0, 0.5, -7.25]]);
        assert!(c.normals.is_none() && c.colors.is_none());
    }

    #[test]
    fn malformed_files_are_errors_that_say_why() {
        let full = ply_bytes(&cloud(), PlyEncoding::Binary);
        assert!(
            read_ply(&full[..full.len() - 5])
                .unwrap_err()
                .contains("truncated")
        );
        assert!(read_ply(&full[..40]).unwrap_err().contains("end_header"));
        let ascii = String::from_utf8(ply_bytes(&cloud(), PlyEncoding::Ascii)).unwrap();
        let cut = &ascii[..ascii.rfind("-1.25").unwrap()];
        assert!(read_ply(cut.as_bytes()).unwrap_err().contains("truncated"));
        let bad = ascii.replace("4 5 6.5", "4 five 6.5");
        assert!(
            read_ply(bad.as_bytes())
                .unwrap_err()
                .contains("\"five\" is not a number")
        );
        let noz = ascii.replace("property float z\n", "");
        assert!(read_ply(noz.as_bytes()).is_err());
        assert!(read_ply(b"hello").is_err());
    }
}
