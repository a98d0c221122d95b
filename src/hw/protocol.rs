//! The projector's serial protocol: framing, CRC, opcodes and events (docs/hardware.md).
//!
//! A frame is `A5 5A | seq u8 | op u8 | len u16 LE | payload | crc u16 LE`, the CRC being
//! CRC-16/CCITT-FALSE over `seq..payload`. A reply carries the request's sequence number and
//! `op | 0x80`, and its payload starts with a status byte (0 = OK). The device also sends
//! unsolicited events with sequence number 0. The command set is modelled on TI's DLPC350
//! (LightCrafter 4500) pattern controllers, with parametric patterns so no images cross the link.

/// Start of every frame.
pub const SYNC: [u8; 2] = [0xA5, 0x5A];
/// Protocol version this build speaks.
pub const PROTOCOL_VERSION: u8 = 1;
/// Largest payload accepted (a guard against a corrupt length field).
pub const MAX_PAYLOAD: usize = 1024;

/// Requests.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Op {
    /// → protocol version u8, firmware major/minor/patch u8 ×3, model (UTF-8, rest).
    Identify = 0x01,
    /// count u8, then per pattern: periods f32, shift_rad f32, orientation u8 (0 vertical,
    /// 1 horizontal), bits u8.
    DefinePatterns = 0x10,
    /// → status bits u8 (see [`validation`]).
    Validate = 0x11,
    /// exposure_us u32, period_us u32.
    SetTiming = 0x12,
    /// mode u8: 0 internal, 1 external.
    TriggerMode = 0x13,
    /// delay_us u32, width_us u32, polarity u8 (0 active high).
    TriggerOut = 0x14,
    Start = 0x20,
    Pause = 0x21,
    Stop = 0x22,
    /// index u8.
    ShowPattern = 0x23,
    Blank = 0x24,
    /// current_ma u16, enable u8.
    Led = 0x30,
    /// → state u8 (0 idle, 1 running, 2 paused), error u16, led_on u8, blanked u8.
    Status = 0x40,
}

impl Op {
    pub fn from_u8(v: u8) -> Option<Op> {
        use Op::*;
        Some(match v {
            0x01 => Identify,
            0x10 => DefinePatterns,
            0x11 => Validate,
            0x12 => SetTiming,
            0x13 => TriggerMode,
            0x14 => TriggerOut,
            0x20 => Start,
            0x21 => Pause,
            0x22 => Stop,
            0x23 => ShowPattern,
            0x24 => Blank,
            0x30 => Led,
            0x40 => Status,
            _ => return None,
        })
    }

    /// Commands that can be repeated without changing the outcome, so a lost reply may be retried.
    pub fn idempotent(self) -> bool {
        !matches!(self, Op::Start | Op::Pause)
    }
}

/// Unsolicited events (sequence number 0).
pub mod event {
    /// index u16, device timestamp u64 µs.
    pub const PATTERN_EXPOSED: u8 = 0xE0;
    /// present u8.
    pub const FINGER_PRESENT: u8 = 0xE1;
}

/// Status bits of a Validate reply.
pub mod validation {
    pub const BAD_EXPOSURE: u8 = 1;
    pub const BAD_PATTERN: u8 = 2;
    pub const TRIGGER_OVERLAP: u8 = 4;
    pub const GAP_TOO_SHORT: u8 = 8;
}

/// Reply status codes.
pub mod status {
    pub const OK: u8 = 0;
    pub const BAD_REQUEST: u8 = 1;
    pub const BAD_STATE: u8 = 2;
    pub const UNKNOWN_OP: u8 = 3;
}

/// One frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub seq: u8,
    pub op: u8,
    pub payload: Vec<u8>,
}

/// CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF).
pub fn crc16(data: &[u8]) -> u16 {
    let mut crc = 0xFFFFu16;
    for &b in data {
        crc ^= (b as u16) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

impl Frame {
    pub fn encode(&self) -> Vec<u8> {
        let mut body = vec![self.seq, self.op];
        body.extend_from_slice(&(self.payload.len() as u16).to_le_bytes());
        body.extend_from_slice(&self.payload);
        let crc = crc16(&body);
        let mut out = SYNC.to_vec();
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc.to_le_bytes());
        out
    }
}

/// Incremental decoder: feed bytes, take frames. Garbage, a bad CRC or an impossible length is
/// skipped by resynchronising on the next SYNC, and counted.
#[derive(Default)]
pub struct Decoder {
    buf: Vec<u8>,
    pub discarded_bytes: usize,
    pub bad_frames: usize,
}

impl Decoder {
    pub fn push(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete valid frame, if any.
    pub fn next_frame(&mut self) -> Option<Frame> {
        loop {
            let start = self.buf.windows(2).position(|w| w == SYNC);
            let Some(start) = start else {
                // Keep a trailing 0xA5: it may be the first half of a SYNC.
                let keep = usize::from(self.buf.last() == Some(&SYNC[0]));
                self.discarded_bytes += self.buf.len() - keep;
                self.buf.drain(..self.buf.len() - keep);
                return None;
            };
            self.discarded_bytes += start;
            self.buf.drain(..start);
            if self.buf.len() < 6 {
                return None;
            }
            let len = u16::from_le_bytes([self.buf[4], self.buf[5]]) as usize;
            if len > MAX_PAYLOAD {
                self.bad_frames += 1;
                self.buf.drain(..2);
                continue;
            }
            let total = 6 + len + 2;
            if self.buf.len() < total {
                // A false SYNC in garbage can announce a long frame that would swallow the real
                // ones behind it: if a complete, valid frame starts later in the buffer, the
                // first SYNC was not one.
                if let Some(q) = (2..self.buf.len().saturating_sub(1))
                    .filter(|&q| self.buf[q..q + 2] == SYNC)
                    .find(|&q| valid_frame_at(&self.buf[q..]))
                {
                    self.bad_frames += 1;
                    self.discarded_bytes += q;
                    self.buf.drain(..q);
                    continue;
                }
                return None;
            }
            let crc = u16::from_le_bytes([self.buf[total - 2], self.buf[total - 1]]);
            if crc16(&self.buf[2..total - 2]) != crc {
                self.bad_frames += 1;
                self.buf.drain(..2);
                continue;
            }
            let f = Frame {
                seq: self.buf[2],
                op: self.buf[3],
                payload: self.buf[6..total - 2].to_vec(),
            };
            self.buf.drain(..total);
            return Some(f);
        }
    }
}

/// Whether `b` starts with a complete frame whose CRC checks.
fn valid_frame_at(b: &[u8]) -> bool {
    if b.len() < 8 || b[..2] != SYNC {
        return false;
    }
    let len = u16::from_le_bytes([b[4], b[5]]) as usize;
    let total = 6 + len + 2;
    len <= MAX_PAYLOAD
        && b.len() >= total
        && crc16(&b[2..total - 2]) == u16::from_le_bytes([b[total - 2], b[total - 1]])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_the_standard_check_value() {
        // CRC-16/CCITT-FALSE of "123456789" is 0x29B1.
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    #[test]
    fn frames_survive_garbage_split_reads_and_corruption() {
        let a = Frame {
            seq: 7,
            op: 0x01,
            payload: vec![],
        };
        let b = Frame {
            seq: 8,
            op: 0x12,
            payload: vec![1, 2, 3, 4, 5, 6, 7, 8],
        };
        let mut corrupt = b.encode();
        corrupt[7] ^= 0x40;
        let mut stream = vec![0x00, 0xA5, 0x13, 0xFF];
        stream.extend(a.encode());
        stream.extend(corrupt);
        stream.extend([0xA5, 0x5A, 0x01]); // a truncated start
        stream.extend(b.encode());
        // A false SYNC announcing a long frame must not swallow the real frame behind it.
        stream.extend([0xA5, 0x5A, 0x07, 0x01, 0x00, 0x02]);
        stream.extend(a.encode());
        let mut d = Decoder::default();
        let mut got = Vec::new();
        for chunk in stream.chunks(3) {
            d.push(chunk);
            while let Some(f) = d.next_frame() {
                got.push(f);
            }
        }
        assert_eq!(got, vec![a.clone(), b.clone(), a]);
        assert!(d.bad_frames >= 1 && d.discarded_bytes >= 4);
    }
}
