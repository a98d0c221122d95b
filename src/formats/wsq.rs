//! WSQ gray-scale fingerprint image compression (FBI, *WSQ Gray-scale Fingerprint Image
//! Compression Specification*, IAFIS-IC-0110 (V3.1), 2010): encoder and decoder.
//!
//! The codec is the specification's: the image is shifted and scaled to ±128, split into 64
//! subbands (60 coded) by the 9/7 biorthogonal filter bank over a fixed 20-node tree with
//! whole-sample symmetric extension, each subband quantised by a uniform scalar quantiser with a
//! dead zone whose bin widths come from the subband variances and the target bit rate
//! (default 0.75 bpp, about 15:1), and the quantised indices Huffman coded in three blocks with the
//! specification's 254-symbol alphabet (zero runs, escapes, coefficients −73…74). The stream is
//! the specification's marker segments: SOI, a NISTCOM comment, DTT, DQT, SOF, DHT + SOB per
//! block, EOI. docs/outputs.md lists every field.
//!
//! The tree geometry, the variance windows, the bit-rate solution and the quantiser are those of
//! NBIS's reference implementation (NIST, public domain), so files interoperate both ways:
//! tests/formats.rs checks rollscan's decoder against the reference decoder's output on
//! reference-written files, and the reference decoder's output on rollscan-written ones
//! (fixtures made by scripts/fixtures/wsq_reference.py). The Huffman code lengths follow JPEG
//! Annex K.2/K.3 with the reserved all-ones code counted (NBIS drops one symbol instead when a
//! code would be longer than 16 bits).
//!
//! Input bounds (checked before anything is allocated): 256 ≤ width, height ≤ 16 384 for the
//! encoder (the specification's smallest image: below it the coarsest subbands hold no
//! variance window), 1 … 16 384 and at most [`MAX_PIXELS`] pixels for the decoder, which needs
//! about 11 bytes per pixel.

use thiserror::Error;

/// Most pixels the decoder accepts (16 Mi: a 8 × 4 inch slap at 1000 ppi); its working memory is
/// about 11 bytes per pixel.
pub const MAX_PIXELS: u64 = 16 * 1024 * 1024;
/// Longest side either direction accepts.
pub const MAX_SIDE: u32 = 16_384;
/// Smallest side the encoder accepts.
pub const MIN_ENCODE_SIDE: u32 = 256;
/// The bit-rate range the encoder accepts, bits per pixel (0.75 ≈ 15:1, 2.25 ≈ 5:1).
pub const BITRATE_RANGE: (f32, f32) = (0.1, 8.0);
/// The FBI's default bit rate for 500 ppi prints.
pub const DEFAULT_BITRATE: f32 = 0.75;

#[derive(Debug, Error)]
pub enum WsqError {
    #[error("not a WSQ file: it does not start with the SOI marker FFA0")]
    NotWsq,
    #[error("truncated at byte {0}: the file ends inside {1}")]
    Truncated(usize, &'static str),
    #[error("byte {at}: {what}")]
    Malformed { at: usize, what: String },
    #[error("{0}")]
    Unsupported(String),
    #[error("image {w} × {h}: {why}")]
    Size { w: u32, h: u32, why: String },
    #[error("bit rate {0} bpp is outside {lo} … {hi}", lo = BITRATE_RANGE.0, hi = BITRATE_RANGE.1)]
    Bitrate(f32),
}

const SOI: u16 = 0xffa0;
const EOI: u16 = 0xffa1;
const SOF: u16 = 0xffa2;
const SOB: u16 = 0xffa3;
const DTT: u16 = 0xffa4;
const DQT: u16 = 0xffa5;
const DHT: u16 = 0xffa6;
const DRT: u16 = 0xffa7;
const COM: u16 = 0xffa8;

/// Analysis lowpass (9 taps) and highpass (7 taps) of the specification's filter bank, with the
/// specification's digits (the computation is in f32, as the reference implementation's).
#[allow(clippy::excessive_precision)]
pub const LOFILT: [f32; 9] = [
    0.03782845550699546,
    -0.02384946501938000,
    -0.11062440441842342,
    0.37740285561265380,
    0.85269867900940344,
    0.37740285561265380,
    -0.11062440441842342,
    -0.02384946501938000,
    0.03782845550699546,
];
#[allow(clippy::excessive_precision)]
pub const HIFILT: [f32; 7] = [
    0.06453888262893845,
    -0.04068941760955844,
    -0.41809227322221221,
    0.78848561640566439,
    -0.41809227322221221,
    -0.04068941760955844,
    0.06453888262893845,
];

const NUM_SUBBANDS: usize = 60;
const STRT_SUBBAND_2: usize = 19;
const STRT_SUBBAND_3: usize = 52;
const MAX_HUFFCOEFF: i32 = 74;
const MAX_HUFFZRUN: u32 = 100;
const HUFF_SYMBOLS: usize = 256;

/// A decoded WSQ image.
#[derive(Clone, Debug)]
pub struct Decoded {
    pub width: u32,
    pub height: u32,
    /// From the NISTCOM comment's PPI (absent when it has none or says −1).
    pub ppi: Option<u32>,
    /// Row-major 8-bit gray, 0 black.
    pub pixels: Vec<u8>,
    /// Every comment segment's text (the NISTCOM one first when present).
    pub comments: Vec<String>,
}

// ---------------------------------------------------------------- trees

#[derive(Clone, Copy, Default, Debug)]
struct WNode {
    x: usize,
    y: usize,
    lenx: usize,
    leny: usize,
    inv_rw: bool,
    inv_cl: bool,
}

#[derive(Clone, Copy, Default, Debug)]
struct QNode {
    x: usize,
    y: usize,
    lenx: usize,
    leny: usize,
}

/// The 20-node decomposition tree and the 64-subband quantisation tree for an image size
/// (specification §3.2 and its figures; the arithmetic is NBIS's `build_w_tree`/`build_q_tree`).
fn trees(width: usize, height: usize) -> ([WNode; 20], [QNode; 64]) {
    let mut w = [WNode::default(); 20];
    for i in [2, 4, 7, 9, 11, 13, 16, 18] {
        w[i].inv_rw = true;
    }
    for i in [3, 5, 8, 9, 12, 13, 17, 18] {
        w[i].inv_cl = true;
    }
    w_tree4(&mut w, 0, 1, width, height, 0, 0, true);
    let (lenx, lenx2) = split(w[1].lenx, false);
    let (leny, leny2) = split(w[1].leny, false);
    w_tree4(&mut w, 4, 6, lenx2, leny, lenx, 0, false);
    w_tree4(&mut w, 5, 10, lenx, leny2, 0, leny, false);
    w_tree4(&mut w, 14, 15, lenx, leny, 0, 0, false);
    w[19].x = 0;
    w[19].y = 0;
    w[19].lenx = w[15].lenx.div_ceil(2);
    w[19].leny = w[15].leny.div_ceil(2);

    let mut q = [QNode::default(); 64];
    q_tree16(&mut q, 3, w[14], false, false);
    q_tree16(&mut q, 19, w[4], false, true);
    q_tree16(&mut q, 48, w[0], false, false);
    q_tree16(&mut q, 35, w[5], true, false);
    q_tree4(&mut q, 0, w[19]);
    (w, q)
}

#[allow(clippy::too_many_arguments)]
fn w_tree4(
    w: &mut [WNode; 20],
    p1: usize,
    p2: usize,
    lenx: usize,
    leny: usize,
    x: usize,
    y: usize,
    stop1: bool,
) {
    w[p1].x = x;
    w[p1].y = y;
    w[p1].lenx = lenx;
    w[p1].leny = leny;
    w[p2].x = x;
    w[p2 + 2].x = x;
    w[p2].y = y;
    w[p2 + 1].y = y;
    // Node 4 is inverted along rows (its smaller highpass half first), node 5 along columns.
    (w[p2].lenx, w[p2 + 1].lenx) = split(lenx, p1 == 4);
    w[p2 + 1].x = w[p2].lenx + x;
    if !stop1 {
        w[p2 + 3].lenx = w[p2 + 1].lenx;
        w[p2 + 3].x = w[p2 + 1].x;
    }
    w[p2 + 2].lenx = w[p2].lenx;
    (w[p2].leny, w[p2 + 2].leny) = split(leny, p1 == 5);
    w[p2 + 2].y = w[p2].leny + y;
    if !stop1 {
        w[p2 + 3].leny = w[p2 + 2].leny;
        w[p2 + 3].y = w[p2 + 2].y;
    }
    w[p2 + 1].leny = w[p2].leny;
}

/// Sizes of a split of `len` into (first, second) where the first half is the larger one unless
/// `second_larger`.
fn split(len: usize, second_larger: bool) -> (usize, usize) {
    if len % 2 == 0 {
        (len / 2, len / 2)
    } else if second_larger {
        (len / 2, len.div_ceil(2))
    } else {
        (len.div_ceil(2), len / 2)
    }
}

/// A 2 × 2 window of subbands at `q[p..p + 4]` filling (x, y, lenx, leny).
fn q_tree4_at(q: &mut [QNode; 64], p: usize, x: usize, y: usize, lenx: usize, leny: usize) {
    let (ax, bx) = split(lenx, false);
    let (ay, by) = split(leny, false);
    q[p] = QNode {
        x,
        y,
        lenx: ax,
        leny: ay,
    };
    q[p + 1] = QNode {
        x: x + ax,
        y,
        lenx: bx,
        leny: ay,
    };
    q[p + 2] = QNode {
        x,
        y: y + ay,
        lenx: ax,
        leny: by,
    };
    q[p + 3] = QNode {
        x: x + ax,
        y: y + ay,
        lenx: bx,
        leny: by,
    };
}

fn q_tree4(q: &mut [QNode; 64], p: usize, n: WNode) {
    q_tree4_at(q, p, n.x, n.y, n.lenx, n.leny);
}

/// A 4 × 4 window of subbands: a 2 × 2 split of the node (the first half smaller along x when
/// `cl`, along y when `rw`), each quarter split 2 × 2 again with its own odd-size rule.
fn q_tree16(q: &mut [QNode; 64], p: usize, n: WNode, rw: bool, cl: bool) {
    let (tempx, temp2x) = split(n.lenx, cl);
    let (tempy, temp2y) = split(n.leny, rw);
    // Top-left quarter: larger halves first.
    q_tree4_at(q, p, n.x, n.y, tempx, tempy);
    // Top-right quarter: along x the second half is the larger one.
    let (ax, bx) = split(temp2x, true);
    let ay = q[p].leny;
    let by = q[p + 2].leny;
    let x4 = n.x + tempx;
    q[p + 4] = QNode {
        x: x4,
        y: n.y,
        lenx: ax,
        leny: ay,
    };
    q[p + 5] = QNode {
        x: x4 + ax,
        y: n.y,
        lenx: bx,
        leny: ay,
    };
    q[p + 6] = QNode {
        x: x4,
        y: q[p + 2].y,
        lenx: ax,
        leny: by,
    };
    q[p + 7] = QNode {
        x: x4 + ax,
        y: q[p + 2].y,
        lenx: bx,
        leny: by,
    };
    // Bottom-left quarter: along y the second half is the larger one; x as the top-left's.
    let (cy, dy) = split(temp2y, true);
    let y8 = n.y + tempy;
    let (lx0, lx1) = (q[p].lenx, q[p + 1].lenx);
    let x1 = q[p + 1].x;
    q[p + 8] = QNode {
        x: n.x,
        y: y8,
        lenx: lx0,
        leny: cy,
    };
    q[p + 9] = QNode {
        x: x1,
        y: y8,
        lenx: lx1,
        leny: cy,
    };
    q[p + 10] = QNode {
        x: n.x,
        y: y8 + cy,
        lenx: lx0,
        leny: dy,
    };
    q[p + 11] = QNode {
        x: x1,
        y: y8 + cy,
        lenx: lx1,
        leny: dy,
    };
    // Bottom-right quarter: x as the top-right's, y as the bottom-left's.
    for (k, (src_x, src_y)) in [(4, 8), (5, 8), (4, 10), (5, 10)].into_iter().enumerate() {
        q[p + 12 + k] = QNode {
            x: q[p + src_x].x,
            y: q[p + src_y].y,
            lenx: q[p + src_x].lenx,
            leny: q[p + src_y].leny,
        };
    }
}

// ---------------------------------------------------------------- filter bank

/// Index into a symmetrically extended sequence of `len` samples: whole-sample (the edge sample
/// not repeated) or half-sample (repeated) at each end.
fn ext(i: isize, len: usize, left_whole: bool, right_whole: bool) -> usize {
    let l = len as isize;
    let period = match (left_whole, right_whole) {
        (true, true) => 2 * (l - 1),
        (false, false) => 2 * l,
        _ => 2 * l - 1,
    };
    if period <= 0 {
        return 0;
    }
    // Shift so the period starts at the left edge; a half-sample left edge repeats sample 0.
    let j = i.rem_euclid(period);
    if j < l {
        j as usize
    } else if right_whole {
        (2 * (l - 1) - j) as usize
    } else {
        (2 * l - 1 - j) as usize
    }
}

/// Lowpass and highpass lengths of a line of `n` samples.
fn band_lengths(n: usize) -> (usize, usize) {
    if n % 2 == 1 {
        (n.div_ceil(2), n / 2)
    } else {
        (n / 2, n / 2)
    }
}

/// One analysis step on a line: lowpass centred on the even samples, highpass on the odd ones,
/// the signal extended whole-sample symmetrically; output lowpass then highpass, or highpass then
/// lowpass when `inv` (the specification's spectral inversion).
fn analyse_line(x: &[f32], out: &mut [f32], inv: bool) {
    let n = x.len();
    let (ll, hl) = band_lengths(n);
    let (lo_at, hi_at) = if inv { (hl, 0) } else { (0, ll) };
    // The line extended by 4 samples each side, so the taps need no edge tests.
    const PAD: isize = 4;
    let xp: Vec<f32> = (-PAD..n as isize + PAD)
        .map(|i| x[ext(i, n, true, true)])
        .collect();
    for k in 0..ll {
        // Taps at 2k − 4 … 2k + 4, i.e. padded 2k … 2k + 8.
        let w = &xp[2 * k..2 * k + 9];
        out[lo_at + k] = LOFILT.iter().zip(w).map(|(f, v)| f * v).sum();
    }
    for k in 0..hl {
        // Taps at 2k + 1 − 3 … 2k + 1 + 3, i.e. padded 2k + 2 … 2k + 8.
        let w = &xp[2 * k + 2..2 * k + 9];
        out[hi_at + k] = HIFILT.iter().zip(w).map(|(f, v)| f * v).sum();
    }
}

/// Synthesis filters: lowpass (7 taps) and highpass (9 taps), derived from the analysis
/// filters the file's transform table carries by the alternating-sign rule.
struct Synthesis {
    lo: Vec<f32>,
    hi: Vec<f32>,
}

impl Synthesis {
    fn from_analysis(lo: &[f32], hi: &[f32]) -> Synthesis {
        let (hc, lc) = ((hi.len() / 2) as isize, (lo.len() / 2) as isize);
        let sign = |k: isize| if k.rem_euclid(2) == 0 { 1.0 } else { -1.0 };
        Synthesis {
            lo: (0..hi.len() as isize)
                .map(|t| sign(t - hc) * hi[t as usize])
                .collect(),
            hi: (0..lo.len() as isize)
                .map(|t| sign(t - lc) * lo[t as usize])
                .collect(),
        }
    }

    /// Inverse of [`analyse_line`]: `bands` holds the lowpass and highpass as analysis wrote
    /// them, `x` gets the `x.len()` samples.
    fn line(&self, bands: &[f32], x: &mut [f32], inv: bool) {
        let n = x.len();
        let (ll, hl) = band_lengths(n);
        let (lo, hi) = if inv {
            (&bands[hl..hl + ll], &bands[..hl])
        } else {
            (&bands[..ll], &bands[ll..ll + hl])
        };
        let odd = n % 2 == 1;
        // The subbands' symmetries follow from the signal's whole-sample extension: the
        // lowpass is whole-sample at the left, and at the right when n is odd; the highpass
        // half-sample at the left, and whole-sample at the right when n is even. Both are
        // extended by PAD coefficients each side once, so the taps need no edge tests.
        const PAD: isize = 4;
        let pad = |band: &[f32], lw: bool, rw: bool| -> Vec<f32> {
            if band.is_empty() {
                return Vec::new();
            }
            (-PAD..band.len() as isize + PAD)
                .map(|i| band[ext(i, band.len(), lw, rw)])
                .collect()
        };
        let lp = pad(lo, true, odd);
        let hp = pad(hi, false, !odd);
        let (lc, hc) = ((self.lo.len() / 2) as isize, (self.hi.len() / 2) as isize);
        for (m, xm) in x.iter_mut().enumerate() {
            let m = m as isize;
            let mut s = 0.0f32;
            if !lp.is_empty() {
                // x[m] += L[k] g0[m − 2k + lc] over the k the filter reaches.
                let k0 = (m - lc + 1).div_euclid(2);
                let mut k = k0;
                while 2 * k <= m + lc {
                    s += self.lo[(m - 2 * k + lc) as usize] * lp[(k + PAD) as usize];
                    k += 1;
                }
            }
            if !hp.is_empty() {
                // x[m] += H[k] g1[m − 2k − 1 + hc].
                let k0 = (m - hc).div_euclid(2);
                let mut k = k0;
                while 2 * k < m + hc {
                    s += self.hi[(m - 2 * k - 1 + hc) as usize] * hp[(k + PAD) as usize];
                    k += 1;
                }
            }
            *xm = s;
        }
    }
}

/// The whole decomposition in place (rows, then columns, node by node).
fn decompose(data: &mut [f32], width: usize, w_tree: &[WNode; 20]) {
    let mut line = Vec::new();
    let mut out = Vec::new();
    for n in w_tree {
        for r in 0..n.leny {
            let row = &mut data[(n.y + r) * width + n.x..][..n.lenx];
            line.clear();
            line.extend_from_slice(row);
            out.resize(n.lenx, 0.0);
            analyse_line(&line, &mut out, n.inv_rw);
            row.copy_from_slice(&out);
        }
        for c in 0..n.lenx {
            line.clear();
            line.extend((0..n.leny).map(|r| data[(n.y + r) * width + n.x + c]));
            out.resize(n.leny, 0.0);
            analyse_line(&line, &mut out, n.inv_cl);
            for (r, v) in out.iter().enumerate() {
                data[(n.y + r) * width + n.x + c] = *v;
            }
        }
    }
}

fn reconstruct(data: &mut [f32], width: usize, w_tree: &[WNode; 20], syn: &Synthesis) {
    let mut line = Vec::new();
    let mut out = Vec::new();
    for n in w_tree.iter().rev() {
        for c in 0..n.lenx {
            line.clear();
            line.extend((0..n.leny).map(|r| data[(n.y + r) * width + n.x + c]));
            out.resize(n.leny, 0.0);
            syn.line(&line, &mut out, n.inv_cl);
            for (r, v) in out.iter().enumerate() {
                data[(n.y + r) * width + n.x + c] = *v;
            }
        }
        for r in 0..n.leny {
            let row = &mut data[(n.y + r) * width + n.x..][..n.lenx];
            line.clear();
            line.extend_from_slice(row);
            out.resize(n.lenx, 0.0);
            syn.line(&line, &mut out, n.inv_rw);
            row.copy_from_slice(&out);
        }
    }
}

// ---------------------------------------------------------------- quantisation

/// Variance of a subband over the specification's window (the central 3/4 × 7/16 when
/// `cropped`), f64 sums.
fn subband_variance(data: &[f32], width: usize, q: QNode, cropped: bool) -> f64 {
    let (x, y, lx, ly) = if cropped {
        (
            q.x + q.lenx / 8,
            q.y + 9 * q.leny / 32,
            3 * q.lenx / 4,
            7 * q.leny / 16,
        )
    } else {
        (q.x, q.y, q.lenx, q.leny)
    };
    let n = (lx * ly) as f64;
    if n < 2.0 {
        return 0.0;
    }
    let (mut s, mut ss) = (0.0f64, 0.0f64);
    for r in 0..ly {
        for &v in &data[(y + r) * width + x..][..lx] {
            s += v as f64;
            ss += v as f64 * v as f64;
        }
    }
    (ss - s * s / n) / (n - 1.0)
}

/// Bin widths Q and zero-bin widths Z per subband for a bit rate (specification §3.3 and its
/// appendix: the subbands whose bit rate would not be positive are dropped until none is).
fn bin_widths(var: &[f64; NUM_SUBBANDS], bitrate: f64) -> ([f64; 64], [f64; 64]) {
    const VARIANCE_THRESH: f64 = 1.01;
    let mut a = [1.0f64; NUM_SUBBANDS];
    a[52..60].copy_from_slice(&[1.32, 1.08, 1.42, 1.08, 1.32, 1.42, 1.08, 1.08]);
    // The reciprocal of the specification's m: the subband's share of the image.
    let m = |k: usize| {
        if k < 4 {
            1.0 / 1024.0
        } else if k < 51 {
            1.0 / 256.0
        } else {
            1.0 / 16.0
        }
    };
    let mut qp = [0.0f64; 64];
    let mut sigma = [0.0f64; NUM_SUBBANDS];
    let mut active: Vec<usize> = Vec::new();
    for k in 0..NUM_SUBBANDS {
        if var[k] >= VARIANCE_THRESH {
            qp[k] = if k < 4 {
                1.0
            } else {
                10.0 / (a[k] * var[k].ln())
            };
            sigma[k] = var[k].sqrt();
            active.push(k);
        }
    }
    let first = active.clone();
    let mut q = 1.0;
    while !active.is_empty() {
        let s: f64 = active.iter().map(|&k| m(k)).sum();
        let p: f64 = active
            .iter()
            .map(|&k| (sigma[k] / qp[k]).powf(m(k)))
            .product();
        q = (2f64.powf(bitrate / s - 1.0) / 2.5) / p.powf(1.0 / s);
        let before = active.len();
        active.retain(|&k| qp[k] / q < 5.0 * sigma[k]);
        if active.len() == before {
            break;
        }
    }
    let mut qb = [0.0f64; 64];
    let mut zb = [0.0f64; 64];
    for &k in &first {
        qb[k] = qp[k] / q;
        zb[k] = 1.2 * qb[k];
    }
    (qb, zb)
}

// ---------------------------------------------------------------- byte and bit I/O

struct Writer {
    out: Vec<u8>,
}

impl Writer {
    fn u8(&mut self, v: u8) {
        self.out.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.out.extend_from_slice(&v.to_be_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.out.extend_from_slice(&v.to_be_bytes());
    }
    /// A non-negative value as (scale, integer) with value = integer / 10^scale, the integer as
    /// large as `limit` allows (the specification's scaled-integer parameters).
    fn scaled(&mut self, v: f64, limit: f64, wide: bool) -> Result<(), WsqError> {
        let (scale, int) = scaled_int(v, limit)?;
        self.u8(scale);
        if wide {
            self.u32(int as u32);
        } else {
            self.u16(int as u16);
        }
        Ok(())
    }
}

fn scaled_int(v: f64, limit: f64) -> Result<(u8, u64), WsqError> {
    if v == 0.0 {
        return Ok((0, 0));
    }
    if !(v.is_finite() && v > 0.0 && v < limit) {
        return Err(WsqError::Unsupported(format!(
            "a table value of {v} cannot be written as a scaled integer below {limit}"
        )));
    }
    let mut scale = 0u8;
    let mut t = v;
    while t * 10.0 < limit && scale < 30 {
        t *= 10.0;
        scale += 1;
    }
    Ok((scale, t.round() as u64))
}

struct BitWriter {
    out: Vec<u8>,
    acc: u8,
    n: u8,
}

impl BitWriter {
    fn put(&mut self, code: u32, size: u8) {
        for b in (0..size).rev() {
            self.acc = (self.acc << 1) | ((code >> b) & 1) as u8;
            self.n += 1;
            if self.n == 8 {
                self.byte();
            }
        }
    }
    fn byte(&mut self) {
        self.out.push(self.acc);
        if self.acc == 0xff {
            // A data byte 0xFF is followed by a stuffed 0x00 so it cannot read as a marker.
            self.out.push(0);
        }
        self.acc = 0;
        self.n = 0;
    }
    /// Pads the last byte with ones (no code is all ones, so the padding never decodes).
    fn flush(&mut self) {
        if self.n > 0 {
            while self.n < 8 {
                self.acc = (self.acc << 1) | 1;
                self.n += 1;
            }
            self.byte();
        }
    }
}

struct Reader<'a> {
    data: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], WsqError> {
        if self.data.len() - self.at < n {
            return Err(WsqError::Truncated(self.data.len(), what));
        }
        let s = &self.data[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, WsqError> {
        Ok(self.take(1, what)?[0])
    }
    fn u16(&mut self, what: &'static str) -> Result<u16, WsqError> {
        let b = self.take(2, what)?;
        Ok(u16::from_be_bytes([b[0], b[1]]))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, WsqError> {
        let b = self.take(4, what)?;
        Ok(u32::from_be_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn bad(&self, what: impl Into<String>) -> WsqError {
        WsqError::Malformed {
            at: self.at,
            what: what.into(),
        }
    }
    fn scaled(&mut self, wide: bool, what: &'static str) -> Result<f64, WsqError> {
        let scale = self.u8(what)?;
        let v = if wide {
            self.u32(what)? as f64
        } else {
            self.u16(what)? as f64
        };
        if scale > 30 {
            return Err(self.bad(format!("{what}: scale exponent {scale} is above 30")));
        }
        Ok(v / 10f64.powi(scale as i32))
    }
}

// ---------------------------------------------------------------- Huffman

/// Category counts of a run of quantised indices (the specification's symbol alphabet: 1–100
/// zero runs, 101/102 8-bit positive/negative escapes, 103/104 16-bit ones, 105/106 8/16-bit
/// zero-run escapes, 180 + v for −73 ≤ v ≤ 74).
fn symbols(q: &[i16], mut emit: impl FnMut(usize, u32, u8)) {
    let coeff = |v: i16, emit: &mut dyn FnMut(usize, u32, u8)| {
        let v = v as i32;
        if v > MAX_HUFFCOEFF {
            if v > 255 {
                emit(103, v as u32, 16);
            } else {
                emit(101, v as u32, 8);
            }
        } else if v < 1 - MAX_HUFFCOEFF {
            if v < -255 {
                emit(104, (-v) as u32, 16);
            } else {
                emit(102, (-v) as u32, 8);
            }
        } else {
            emit((v + 180) as usize, 0, 0);
        }
    };
    let run = |r: u32, emit: &mut dyn FnMut(usize, u32, u8)| {
        if r <= MAX_HUFFZRUN {
            emit(r as usize, 0, 0);
        } else if r <= 0xff {
            emit(105, r, 8);
        } else {
            emit(106, r, 16);
        }
    };
    let mut zeros = 0u32;
    for &v in q {
        if v == 0 {
            zeros += 1;
            if zeros == 0xffff {
                run(zeros, &mut emit);
                zeros = 0;
            }
            continue;
        }
        if zeros > 0 {
            run(zeros, &mut emit);
            zeros = 0;
        }
        coeff(v, &mut emit);
    }
    if zeros > 0 {
        run(zeros, &mut emit);
    }
}

/// A Huffman table: BITS (codes per length 1–16) and HUFFVAL, and the encoder's (code, size)
/// per symbol.
struct Table {
    bits: [u8; 16],
    values: Vec<u8>,
}

impl Table {
    /// JPEG Annex K.2 code sizes from symbol frequencies, with one reserved symbol so no code is
    /// all ones, limited to 16 bits by K.3's adjustment.
    fn from_counts(counts: &[u64; HUFF_SYMBOLS]) -> Table {
        if counts.iter().all(|&c| c == 0) {
            // Empty blocks (every subband dropped): a table without codes.
            return Table {
                bits: [0; 16],
                values: Vec::new(),
            };
        }
        let n = HUFF_SYMBOLS + 1;
        let mut freq: Vec<u64> = counts.to_vec();
        freq.push(1); // the reserved symbol
        let mut size = vec![0u32; n];
        let mut others = vec![usize::MAX; n];
        loop {
            // v1: least frequency (ties: the larger symbol); v2: the next least.
            let (mut v1, mut v2) = (usize::MAX, usize::MAX);
            for i in 0..n {
                if freq[i] == 0 {
                    continue;
                }
                if v1 == usize::MAX || freq[i] <= freq[v1] {
                    v2 = v1;
                    v1 = i;
                } else if v2 == usize::MAX || freq[i] <= freq[v2] {
                    v2 = i;
                }
            }
            if v2 == usize::MAX {
                break;
            }
            freq[v1] += freq[v2];
            freq[v2] = 0;
            let mut c = v1;
            size[c] += 1;
            while others[c] != usize::MAX {
                c = others[c];
                size[c] += 1;
            }
            others[c] = v2;
            let mut c = v2;
            size[c] += 1;
            while others[c] != usize::MAX {
                c = others[c];
                size[c] += 1;
            }
        }
        let mut bits = [0u32; 33];
        for &s in &size {
            if s > 0 {
                bits[s.min(32) as usize] += 1;
            }
        }
        // K.3: move codes longer than 16 bits up the tree.
        let mut i = 32;
        while i > 16 {
            while bits[i] > 0 {
                let mut j = i - 2;
                while bits[j] == 0 {
                    j -= 1;
                }
                bits[i] -= 2;
                bits[i - 1] += 1;
                bits[j + 1] += 2;
                bits[j] -= 1;
            }
            i -= 1;
        }
        // Drop the reserved symbol's code (the last of the longest length).
        while bits[i] == 0 {
            i -= 1;
        }
        bits[i] -= 1;
        // HUFFVAL: symbols by code size, then by value; the reserved one (largest value among
        // the longest) is left out.
        let mut order: Vec<usize> = (0..HUFF_SYMBOLS).filter(|&s| size[s] > 0).collect();
        order.sort_by_key(|&s| (size[s], s));
        let mut out = [0u8; 16];
        for (l, b) in out.iter_mut().enumerate() {
            *b = bits[l + 1] as u8;
        }
        Table {
            bits: out,
            values: order.into_iter().map(|s| s as u8).collect(),
        }
    }

    /// Canonical codes (JPEG C.2): (code, size) in HUFFVAL order.
    fn codes(&self) -> Vec<(u32, u8)> {
        let mut out = Vec::with_capacity(self.values.len());
        let mut code = 0u32;
        for (l, &count) in self.bits.iter().enumerate() {
            for _ in 0..count {
                out.push((code, l as u8 + 1));
                code += 1;
            }
            code <<= 1;
        }
        out
    }

    fn encoder(&self) -> Vec<(u32, u8)> {
        let mut enc = vec![(0u32, 0u8); HUFF_SYMBOLS];
        for (&v, c) in self.values.iter().zip(self.codes()) {
            enc[v as usize] = c;
        }
        enc
    }

    fn write(&self, w: &mut Writer, id: u8) {
        w.u16(DHT);
        w.u16((3 + 16 + self.values.len()) as u16);
        w.u8(id);
        for &b in &self.bits {
            w.u8(b);
        }
        w.out.extend_from_slice(&self.values);
    }
}

/// The decoder's view of a table (JPEG F.2.2.3: MAXCODE, MINCODE, VALPTR per length).
#[derive(Clone)]
struct DecodeTable {
    maxcode: [i32; 17],
    mincode: [i32; 17],
    valptr: [usize; 17],
    values: Vec<u8>,
}

impl DecodeTable {
    fn new(bits: [u8; 16], values: Vec<u8>, r: &Reader) -> Result<DecodeTable, WsqError> {
        let t = Table { bits, values };
        let codes = t.codes();
        // A valid prefix code: the canonical codes of each length fit in that many bits, and
        // none is all ones (the specification reserves it).
        for &(c, s) in &codes {
            if c >= 1 << s {
                return Err(r.bad("the Huffman table's code lengths overflow (not a prefix code)"));
            }
            if c == (1 << s) - 1 {
                return Err(r.bad("the Huffman table has an all-ones code, which WSQ reserves"));
            }
        }
        let mut d = DecodeTable {
            maxcode: [-1; 17],
            mincode: [0; 17],
            valptr: [0; 17],
            values: t.values,
        };
        let mut k = 0usize;
        for l in 1..=16 {
            let n = t.bits[l - 1] as usize;
            if n == 0 {
                continue;
            }
            d.valptr[l] = k;
            d.mincode[l] = codes[k].0 as i32;
            d.maxcode[l] = codes[k + n - 1].0 as i32;
            k += n;
        }
        Ok(d)
    }
}

/// Bits of one block's entropy-coded data, up to the next marker.
struct BitReader<'a> {
    data: &'a [u8],
    at: usize,
    acc: u32,
    n: u8,
}

enum Bit {
    One(u32),
    Marker,
}

impl<'a> BitReader<'a> {
    fn bit(&mut self) -> Result<Bit, WsqError> {
        if self.n == 0 {
            let Some(&b) = self.data.get(self.at) else {
                return Err(WsqError::Truncated(self.data.len(), "block data"));
            };
            if b == 0xff {
                match self.data.get(self.at + 1) {
                    None => return Err(WsqError::Truncated(self.data.len(), "block data")),
                    Some(0) => self.at += 2,
                    Some(_) => return Ok(Bit::Marker),
                }
            } else {
                self.at += 1;
            }
            self.acc = b as u32;
            self.n = 8;
        }
        self.n -= 1;
        Ok(Bit::One((self.acc >> self.n) & 1))
    }

    fn bits(&mut self, count: u8) -> Result<u32, WsqError> {
        let mut v = 0;
        for _ in 0..count {
            match self.bit()? {
                Bit::One(b) => v = (v << 1) | b,
                Bit::Marker => {
                    return Err(WsqError::Malformed {
                        at: self.at,
                        what: "a marker inside an escape's value bits".into(),
                    });
                }
            }
        }
        Ok(v)
    }

    /// The next symbol, or `None` at the marker that ends the block.
    fn symbol(&mut self, t: &DecodeTable) -> Result<Option<u8>, WsqError> {
        let mut code = 0i32;
        for l in 1..=16 {
            match self.bit()? {
                Bit::One(b) => code = (code << 1) | b as i32,
                Bit::Marker => return Ok(None),
            }
            if code <= t.maxcode[l] {
                let k = t.valptr[l] + (code - t.mincode[l]) as usize;
                return t
                    .values
                    .get(k)
                    .copied()
                    .map(Some)
                    .ok_or(WsqError::Malformed {
                        at: self.at,
                        what: "a Huffman code past the table's values".into(),
                    });
            }
        }
        Err(WsqError::Malformed {
            at: self.at,
            what: "a Huffman code longer than 16 bits".into(),
        })
    }
}

// ---------------------------------------------------------------- encoder

/// The NISTCOM comment NBIS writes (its field order and number format), which the reference
/// decoder reads the PPI from.
fn nistcom(w: u32, h: u32, ppi: u32, bitrate: f32) -> String {
    format!(
        "NIST_COM 9\nPIX_WIDTH {w}\nPIX_HEIGHT {h}\nPIX_DEPTH 8\nPPI {ppi}\nLOSSY 1\n\
         COLORSPACE GRAY\nCOMPRESSION WSQ\nWSQ_BITRATE {bitrate:.6}"
    )
}

fn comment(w: &mut Writer, text: &str) -> Result<(), WsqError> {
    let b = text.as_bytes();
    if b.len() > 65_533 {
        return Err(WsqError::Unsupported(format!(
            "a comment of {} bytes is longer than a segment holds (65 533)",
            b.len()
        )));
    }
    w.u16(COM);
    w.u16(b.len() as u16 + 2);
    w.out.extend_from_slice(b);
    Ok(())
}

/// Encodes 8-bit gray pixels (row-major, 0 black) at `bitrate` bits per pixel. `ppi` goes into
/// the NISTCOM comment; `comment_text`, if any, into a second comment segment.
pub fn encode(
    pixels: &[u8],
    width: u32,
    height: u32,
    ppi: u32,
    bitrate: f32,
    comment_text: Option<&str>,
) -> Result<Vec<u8>, WsqError> {
    let size_err = |why: &str| WsqError::Size {
        w: width,
        h: height,
        why: why.into(),
    };
    if width < MIN_ENCODE_SIDE || height < MIN_ENCODE_SIDE {
        return Err(size_err("WSQ needs at least 256 pixels each way"));
    }
    if width > MAX_SIDE || height > MAX_SIDE || width as u64 * height as u64 > MAX_PIXELS {
        return Err(size_err(
            "larger than rollscan's WSQ limit (16 384 a side, 16 Mi pixels)",
        ));
    }
    if pixels.len() != width as usize * height as usize {
        return Err(size_err(&format!("{} pixels given", pixels.len())));
    }
    if !(bitrate >= BITRATE_RANGE.0 && bitrate <= BITRATE_RANGE.1) {
        return Err(WsqError::Bitrate(bitrate));
    }
    let (w, h) = (width as usize, height as usize);
    // Shift to zero mean and scale to ±128.
    let sum: u64 = pixels.iter().map(|&p| p as u64).sum();
    let mean = sum as f64 / pixels.len() as f64;
    let (lo, hi) = pixels
        .iter()
        .fold((255u8, 0u8), |(a, b), &p| (a.min(p), b.max(p)));
    let mut r_scale = (mean - lo as f64).max(hi as f64 - mean) / 128.0;
    if r_scale == 0.0 {
        r_scale = 1.0; // a uniform image: every coefficient is zero
    }
    // The decoder reconstructs with the header's rounded values; encode with the same.
    let m_shift = rounded(mean, 65_535.0)?;
    let r_scale = rounded(r_scale, 65_535.0)?;
    let mut data: Vec<f32> = pixels
        .iter()
        .map(|&p| ((p as f64 - m_shift) / r_scale) as f32)
        .collect();
    let (w_tree, q_tree) = trees(w, h);
    decompose(&mut data, w, &w_tree);

    // The specification's rule: the variances are taken over each subband's central window,
    // unless the four lowest subbands' windowed variances sum below 20 000, when they are
    // taken over the whole subbands.
    let low: f64 = (0..4)
        .map(|k| subband_variance(&data, w, q_tree[k], true))
        .sum();
    let mut var = [0.0f64; NUM_SUBBANDS];
    for (k, v) in var.iter_mut().enumerate() {
        *v = subband_variance(&data, w, q_tree[k], low >= 20_000.0);
    }
    let (qb, zb) = bin_widths(&var, bitrate as f64);
    // The decoder dequantises with the table's rounded widths; quantise with them too.
    let mut qbin = [0.0f64; 64];
    let mut zbin = [0.0f64; 64];
    for k in 0..NUM_SUBBANDS {
        if qb[k] > 0.0 {
            qbin[k] = rounded(qb[k], 65_535.0)?;
            zbin[k] = rounded(zb[k], 65_535.0)?;
        }
    }
    let mut q: Vec<i16> = Vec::with_capacity(w * h);
    let mut block_len = [0usize; 3];
    for (k, node) in q_tree.iter().enumerate().take(NUM_SUBBANDS) {
        if qbin[k] == 0.0 {
            continue;
        }
        let z = zbin[k] / 2.0;
        for r in 0..node.leny {
            for &v in &data[(node.y + r) * w + node.x..][..node.lenx] {
                let v = v as f64;
                let i = if -z <= v && v <= z {
                    0
                } else if v > 0.0 {
                    ((v - z) / qbin[k] + 1.0) as i64
                } else {
                    ((v + z) / qbin[k] - 1.0) as i64
                };
                q.push(
                    i.clamp(-0xffff, 0xffff)
                        .clamp(i16::MIN as i64, i16::MAX as i64) as i16,
                );
            }
        }
        block_len[match k {
            k if k < STRT_SUBBAND_2 => 0,
            k if k < STRT_SUBBAND_3 => 1,
            _ => 2,
        }] += node.lenx * node.leny;
    }
    drop(data);

    let mut wr = Writer {
        out: Vec::with_capacity(w * h / 8 + 4096),
    };
    wr.u16(SOI);
    comment(&mut wr, &nistcom(width, height, ppi, bitrate))?;
    if let Some(t) = comment_text {
        comment(&mut wr, t)?;
    }
    // DTT: the analysis filters' right halves (the centre tap first).
    wr.u16(DTT);
    wr.u16(58);
    wr.u8(LOFILT.len() as u8);
    wr.u8(HIFILT.len() as u8);
    for &f in LOFILT[LOFILT.len() / 2..]
        .iter()
        .chain(&HIFILT[HIFILT.len() / 2..])
    {
        wr.u8((f < 0.0) as u8);
        wr.scaled(f.abs() as f64, 4_294_967_295.0, true)?;
    }
    // DQT: bin centre 0.44, then Q and Z per subband.
    wr.u16(DQT);
    wr.u16(389);
    wr.u8(2);
    wr.u16(44);
    for k in 0..64 {
        wr.scaled(qbin[k], 65_535.0, false)?;
        wr.scaled(zbin[k], 65_535.0, false)?;
    }
    // SOF.
    wr.u16(SOF);
    wr.u16(17);
    wr.u8(0);
    wr.u8(255);
    wr.u16(height as u16);
    wr.u16(width as u16);
    wr.scaled(m_shift, 65_535.0, false)?;
    wr.scaled(r_scale, 65_535.0, false)?;
    wr.u8(2); // encoder number: WSQ 3.1's
    wr.u16(0); // software implementation number: unregistered
    // Blocks: table 0 codes the first, table 1 the other two (counted together).
    let (b1, rest) = q.split_at(block_len[0]);
    let (b2, b3) = rest.split_at(block_len[1]);
    let table_of = |blocks: &[&[i16]]| {
        let mut counts = [0u64; HUFF_SYMBOLS];
        for b in blocks {
            symbols(b, |s, _, _| counts[s] += 1);
        }
        Table::from_counts(&counts)
    };
    let tables = [table_of(&[b1]), table_of(&[b2, b3])];
    let encoders = [tables[0].encoder(), tables[1].encoder()];
    for (i, block) in [b1, b2, b3].into_iter().enumerate() {
        let id = i.min(1);
        if i < 2 {
            tables[id].write(&mut wr, id as u8);
        }
        wr.u16(SOB);
        wr.u16(3);
        wr.u8(id as u8);
        let mut bw = BitWriter {
            out: std::mem::take(&mut wr.out),
            acc: 0,
            n: 0,
        };
        symbols(block, |s, extra, n| {
            let (c, sz) = encoders[id][s];
            bw.put(c, sz);
            if n > 0 {
                bw.put(extra, n);
            }
        });
        bw.flush();
        wr.out = bw.out;
    }
    wr.u16(EOI);
    Ok(wr.out)
}

/// `v` as the scaled integer the file will hold, read back.
fn rounded(v: f64, limit: f64) -> Result<f64, WsqError> {
    let (s, i) = scaled_int(v, limit)?;
    Ok(i as f64 / 10f64.powi(s as i32))
}

// ---------------------------------------------------------------- decoder

struct Tables {
    dtt: Option<Synthesis>,
    /// Bin centre, Q and Z per subband.
    dqt: Option<(f64, [f64; 64], [f64; 64])>,
    dht: [Option<DecodeTable>; 8],
    comments: Vec<String>,
}

fn read_table(marker: u16, r: &mut Reader, t: &mut Tables) -> Result<(), WsqError> {
    let start = r.at;
    let len = r.u16("a segment length")? as usize;
    if len < 2 {
        return Err(r.bad(format!("segment length {len} is below 2")));
    }
    let end = start + len;
    if end > r.data.len() {
        return Err(WsqError::Truncated(r.data.len(), "a table segment"));
    }
    match marker {
        DTT => {
            let lo_n = r.u8("the transform table")? as usize;
            let hi_n = r.u8("the transform table")? as usize;
            if (lo_n, hi_n) != (9, 7) {
                return Err(WsqError::Unsupported(format!(
                    "a {lo_n}/{hi_n}-tap filter bank; rollscan decodes the specification's 9/7 one"
                )));
            }
            let mut half = |n: usize| -> Result<Vec<f32>, WsqError> {
                (0..n)
                    .map(|_| {
                        let sign = r.u8("the transform table")?;
                        let v = r.scaled(true, "the transform table")?;
                        Ok(if sign != 0 { -v } else { v } as f32)
                    })
                    .collect()
            };
            let lo_half = half(5)?;
            let hi_half = half(4)?;
            let mirror =
                |h: &[f32]| -> Vec<f32> { h.iter().rev().chain(&h[1..]).copied().collect() };
            let (lo, hi) = (mirror(&lo_half), mirror(&hi_half));
            // The specification's filters to 1e-6, or the file is not a WSQ 9/7 stream.
            let off = lo.iter().zip(&LOFILT).chain(hi.iter().zip(&HIFILT));
            if off.map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max) > 1e-6 {
                return Err(WsqError::Unsupported(
                    "the transform table's taps are not the specification's 9/7 filters".into(),
                ));
            }
            t.dtt = Some(Synthesis::from_analysis(&lo, &hi));
        }
        DQT => {
            let c = r.scaled(false, "the quantisation table")?;
            let mut q = [0.0; 64];
            let mut z = [0.0; 64];
            for k in 0..64 {
                q[k] = r.scaled(false, "the quantisation table")?;
                z[k] = r.scaled(false, "the quantisation table")?;
            }
            t.dqt = Some((c, q, z));
        }
        DHT => {
            while r.at < end {
                let id = r.u8("a Huffman table")? as usize;
                if id >= 8 {
                    return Err(r.bad(format!("Huffman table id {id} is above 7")));
                }
                let mut bits = [0u8; 16];
                for b in &mut bits {
                    *b = r.u8("a Huffman table")?;
                }
                let n: usize = bits.iter().map(|&b| b as usize).sum();
                if n > HUFF_SYMBOLS {
                    return Err(r.bad(format!("a Huffman table with {n} codes (at most 256)")));
                }
                let values = r.take(n, "a Huffman table")?.to_vec();
                t.dht[id] = Some(DecodeTable::new(bits, values, r)?);
            }
        }
        COM => {
            let b = r.take(len - 2, "a comment")?;
            t.comments.push(String::from_utf8_lossy(b).into_owned());
        }
        DRT => {
            return Err(WsqError::Unsupported(
                "restart intervals (DRT) are not supported".into(),
            ));
        }
        _ => return Err(r.bad(format!("unexpected marker {marker:04X}"))),
    }
    if r.at != end {
        return Err(WsqError::Malformed {
            at: start,
            what: format!(
                "segment {marker:04X} says {len} bytes but holds {}",
                r.at - start
            ),
        });
    }
    Ok(())
}

fn marker(r: &mut Reader) -> Result<u16, WsqError> {
    let m = r.u16("a marker")?;
    if !(SOI..=COM).contains(&m) {
        r.at -= 2;
        return Err(r.bad(format!("{m:04X} where a WSQ marker (FFA0–FFA8) belongs")));
    }
    Ok(m)
}

/// Decodes a WSQ file. Every length, size and count is checked against the file and the limits
/// above before it is used.
pub fn decode(bytes: &[u8]) -> Result<Decoded, WsqError> {
    if bytes.len() < 2 || bytes[..2] != [0xff, 0xa0] {
        return Err(WsqError::NotWsq);
    }
    let mut r = Reader { data: bytes, at: 2 };
    let mut t = Tables {
        dtt: None,
        dqt: None,
        dht: Default::default(),
        comments: Vec::new(),
    };
    let mut m = marker(&mut r)?;
    while m != SOF {
        if m == SOB || m == EOI || m == SOI {
            return Err(r.bad(format!("marker {m:04X} before the frame header")));
        }
        read_table(m, &mut r, &mut t)?;
        m = marker(&mut r)?;
    }
    let len = r.u16("the frame header")?;
    if len != 17 {
        return Err(r.bad(format!("frame header length {len} (17 expected)")));
    }
    let _black = r.u8("the frame header")?;
    let _white = r.u8("the frame header")?;
    let height = r.u16("the frame header")? as u32;
    let width = r.u16("the frame header")? as u32;
    let m_shift = r.scaled(false, "the frame header")?;
    let r_scale = r.scaled(false, "the frame header")?;
    let _encoder = r.u8("the frame header")?;
    let _software = r.u16("the frame header")?;
    if width == 0 || height == 0 || width as u64 * height as u64 > MAX_PIXELS {
        return Err(WsqError::Size {
            w: width,
            h: height,
            why: format!("outside 1 … {MAX_PIXELS} pixels"),
        });
    }
    let (w, h) = (width as usize, height as usize);
    let (w_tree, q_tree) = trees(w, h);

    let mut q: Vec<i16> = Vec::new();
    let mut capacity: Option<usize> = None;
    let mut blocks = 0;
    m = marker(&mut r)?;
    loop {
        match m {
            EOI => break,
            SOB => {
                let len = r.u16("a block header")?;
                if len != 3 {
                    return Err(r.bad(format!("block header length {len} (3 expected)")));
                }
                let id = r.u8("a block header")? as usize;
                let table =
                    t.dht.get(id).and_then(|x| x.clone()).ok_or_else(|| {
                        r.bad(format!("block uses Huffman table {id}, not defined"))
                    })?;
                let (_, qb, _) = t
                    .dqt
                    .as_ref()
                    .ok_or_else(|| r.bad("a block before the quantisation table"))?;
                let cap = *capacity.get_or_insert_with(|| {
                    (0..NUM_SUBBANDS)
                        .filter(|&k| qb[k] != 0.0)
                        .map(|k| q_tree[k].lenx * q_tree[k].leny)
                        .sum()
                });
                if q.capacity() < cap {
                    q.reserve_exact(cap - q.len());
                }
                blocks += 1;
                let mut br = BitReader {
                    data: bytes,
                    at: r.at,
                    acc: 0,
                    n: 0,
                };
                let overflow = |at| WsqError::Malformed {
                    at,
                    what: format!(
                        "the blocks hold more than the {cap} coefficients the subbands take"
                    ),
                };
                while let Some(s) = br.symbol(&table)? {
                    match s {
                        1..=100 => {
                            if q.len() + s as usize > cap {
                                return Err(overflow(br.at));
                            }
                            q.resize(q.len() + s as usize, 0);
                        }
                        101..=104 => {
                            let v = br.bits(if s < 103 { 8 } else { 16 })? as i32;
                            let v = if s % 2 == 1 { v } else { -v };
                            if q.len() >= cap {
                                return Err(overflow(br.at));
                            }
                            q.push(v.clamp(i16::MIN as i32, i16::MAX as i32) as i16);
                        }
                        105 | 106 => {
                            let n = br.bits(if s == 105 { 8 } else { 16 })? as usize;
                            if q.len() + n > cap {
                                return Err(overflow(br.at));
                            }
                            q.resize(q.len() + n, 0);
                        }
                        107..=254 => {
                            if q.len() >= cap {
                                return Err(overflow(br.at));
                            }
                            q.push(s as i16 - 180);
                        }
                        _ => {
                            return Err(WsqError::Malformed {
                                at: br.at,
                                what: format!("Huffman symbol {s} is not in WSQ's alphabet"),
                            });
                        }
                    }
                }
                r.at = br.at;
                m = marker(&mut r)?;
            }
            SOI | SOF => return Err(r.bad(format!("a second {m:04X} marker"))),
            _ => {
                read_table(m, &mut r, &mut t)?;
                m = marker(&mut r)?;
            }
        }
    }
    if blocks == 0 {
        return Err(r.bad("no data blocks"));
    }
    let syn = t.dtt.ok_or_else(|| r.bad("no transform table (DTT)"))?;
    let (c, qb, zb) = t.dqt.ok_or_else(|| r.bad("no quantisation table (DQT)"))?;
    let cap = capacity.unwrap_or(0);
    if q.len() != cap {
        return Err(WsqError::Malformed {
            at: r.at,
            what: format!(
                "the blocks hold {} coefficients, the subbands take {cap}",
                q.len()
            ),
        });
    }
    // Dequantise into the subbands' places.
    let mut data = vec![0.0f32; w * h];
    let mut it = q.iter();
    for k in 0..NUM_SUBBANDS {
        if qb[k] == 0.0 {
            continue;
        }
        let n = q_tree[k];
        for row in 0..n.leny {
            for v in &mut data[(n.y + row) * w + n.x..][..n.lenx] {
                let i = *it.next().unwrap_or(&0) as f64;
                *v = if i > 0.0 {
                    qb[k] * (i - c) + zb[k] / 2.0
                } else if i < 0.0 {
                    qb[k] * (i + c) - zb[k] / 2.0
                } else {
                    0.0
                } as f32;
            }
        }
    }
    drop(q);
    reconstruct(&mut data, w, &w_tree, &syn);
    let pixels = data
        .iter()
        .map(|&v| (v as f64 * r_scale + m_shift + 0.5).clamp(0.0, 255.0) as u8)
        .collect();
    let ppi = t
        .comments
        .iter()
        .find(|c| c.starts_with("NIST_COM"))
        .and_then(|c| {
            c.lines()
                .find_map(|l| l.strip_prefix("PPI ").map(|v| v.trim().parse::<i64>().ok()))
        })
        .flatten()
        .and_then(|p| u32::try_from(p).ok().filter(|&p| p > 0 && p <= 100_000));
    let mut comments = t.comments;
    comments.sort_by_key(|c| !c.starts_with("NIST_COM"));
    Ok(Decoded {
        width,
        height,
        ppi,
        pixels,
        comments,
    })
}

/// Peak signal-to-noise ratio of `b` against `a`, dB (∞ when equal).
pub fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
        .sum::<f64>()
        / a.len().max(1) as f64;
    10.0 * (255.0f64 * 255.0 / mse).log10()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg(seed: &mut u64) -> f32 {
        *seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((*seed >> 33) as f32 / (1u64 << 31) as f32) - 0.5
    }

    #[test]
    fn one_level_is_perfect_reconstruction_for_every_length_and_inversion() {
        let syn = Synthesis::from_analysis(&LOFILT, &HIFILT);
        let mut seed = 7;
        for n in 2..40 {
            for inv in [false, true] {
                let x: Vec<f32> = (0..n).map(|_| lcg(&mut seed) * 200.0).collect();
                let mut bands = vec![0.0; n];
                analyse_line(&x, &mut bands, inv);
                let mut y = vec![0.0; n];
                syn.line(&bands, &mut y, inv);
                let err = x
                    .iter()
                    .zip(&y)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f32::max);
                assert!(err < 2e-3, "n {n} inv {inv}: max error {err}");
            }
        }
    }

    #[test]
    fn the_quantisation_tree_tiles_the_image() {
        for (w, h) in [(256, 256), (545, 623), (300, 257), (1024, 777)] {
            let (_, q) = trees(w, h);
            let mut hit = vec![0u8; w * h];
            for n in &q[..64] {
                for r in 0..n.leny {
                    for c in 0..n.lenx {
                        hit[(n.y + r) * w + n.x + c] += 1;
                    }
                }
            }
            // Subbands 60-63 are the unused corner; the 64 together cover each pixel once.
            let twice = hit.iter().filter(|&&x| x > 1).count();
            let covered = hit.iter().filter(|&&x| x == 1).count();
            assert_eq!(twice, 0, "{w}×{h}");
            let corner: usize = q[60..64].iter().map(|n| n.lenx * n.leny).sum();
            assert!(
                covered + corner >= w * h - corner,
                "{w}×{h}: {covered} covered"
            );
        }
    }

    #[test]
    fn uniform_and_two_level_images_round_trip() {
        let (w, h) = (256u32, 300u32);
        for px in [
            vec![77u8; (w * h) as usize],
            (0..w * h)
                .map(|i| if i % w < w / 2 { 10 } else { 240 })
                .collect(),
        ] {
            let b = encode(&px, w, h, 500, 0.75, None).unwrap();
            let d = decode(&b).unwrap();
            assert!(psnr(&px, &d.pixels) > 20.0, "{}", psnr(&px, &d.pixels));
        }
    }

    #[test]
    fn round_trip_of_a_ridge_pattern_keeps_its_detail() {
        let (w, h) = (320u32, 400u32);
        let px: Vec<u8> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                let r = ((x - 160.0).powi(2) + (y - 180.0).powi(2)).sqrt();
                (128.0 + 100.0 * (r * 2.0 * std::f64::consts::PI / 9.0).cos()) as u8
            })
            .collect();
        let bytes = encode(&px, w, h, 500, 0.75, Some("test")).unwrap();
        let d = decode(&bytes).unwrap();
        assert_eq!((d.width, d.height, d.ppi), (w, h, Some(500)));
        let bpp = bytes.len() as f64 * 8.0 / (w * h) as f64;
        assert!(bpp < 1.0, "{bpp} bpp");
        let p = psnr(&px, &d.pixels);
        assert!(p > 30.0, "PSNR {p} dB at {bpp} bpp");
        assert_eq!(d.comments.len(), 2);
    }
}
