//! The projector driver: requests and replies over a serial port, with timeouts, bounded retries
//! of idempotent commands, resynchronisation after garbage or a lost byte, a version handshake,
//! and the projector blanked with its LED off whenever the driver goes away.

use super::protocol::{self, Decoder, Frame, Op, event, status};
use std::collections::VecDeque;
use std::io::{Read, Write};
use std::time::{Duration, Instant};

/// What went wrong talking to the projector; `transient` ones may succeed on a retry.
#[derive(Debug, thiserror::Error)]
pub enum ProjectorError {
    #[error("projector {device}: no reply to {op:?} within {timeout_ms} ms ({attempts} attempts)")]
    Timeout {
        device: String,
        op: Op,
        timeout_ms: u64,
        attempts: u32,
    },
    #[error("projector {device}: {op:?} failed with status {status}")]
    Status { device: String, op: Op, status: u8 },
    #[error("projector {device}: speaks protocol {got}, this rollscan speaks {want}")]
    Version { device: String, got: u8, want: u8 },
    #[error("projector {device}: malformed reply to {op:?}: {why}")]
    Malformed { device: String, op: Op, why: String },
    #[error("projector {device}: {source}")]
    Io {
        device: String,
        source: std::io::Error,
    },
}

impl ProjectorError {
    /// Whether retrying the scan may succeed (a timeout) rather than the device being gone.
    pub fn transient(&self) -> bool {
        matches!(self, ProjectorError::Timeout { .. })
    }
}

/// An unsolicited event from the projector.
#[derive(Clone, Debug, PartialEq)]
pub enum Event {
    PatternExposed { index: u16, timestamp_us: u64 },
    FingerPresent(bool),
}

/// What the handshake learned.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceInfo {
    pub protocol: u8,
    pub firmware: [u8; 3],
    pub model: String,
}

impl std::fmt::Display for DeviceInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        let [a, b, c] = self.firmware;
        write!(
            f,
            "{} firmware {a}.{b}.{c}, protocol {}",
            self.model, self.protocol
        )
    }
}

/// A serial link to the projector. Generic over the port so it runs on a real tty, a
/// pseudo-terminal or anything else that reads and writes bytes with a read timeout.
pub struct ProjectorLink<P: Read + Write> {
    port: P,
    device: String,
    decoder: Decoder,
    seq: u8,
    timeout: Duration,
    retries: u32,
    /// Events received while waiting for replies, oldest first.
    pub events: VecDeque<Event>,
}

impl<P: Read + Write> ProjectorLink<P> {
    /// Wraps an open port (whose own read timeout should be short, e.g. 10 ms) and performs the
    /// version handshake.
    pub fn open(
        port: P,
        device: &str,
        timeout: Duration,
        retries: u32,
    ) -> Result<(Self, DeviceInfo), ProjectorError> {
        let mut link = ProjectorLink {
            port,
            device: device.to_string(),
            decoder: Decoder::default(),
            seq: 0,
            timeout,
            retries,
            events: VecDeque::new(),
        };
        let r = link.request(Op::Identify, &[])?;
        if r.len() < 4 {
            return Err(link.malformed(Op::Identify, "identify reply shorter than 4 bytes"));
        }
        let info = DeviceInfo {
            protocol: r[0],
            firmware: [r[1], r[2], r[3]],
            model: String::from_utf8_lossy(&r[4..]).into_owned(),
        };
        if info.protocol != protocol::PROTOCOL_VERSION {
            return Err(ProjectorError::Version {
                device: link.device.clone(),
                got: info.protocol,
                want: protocol::PROTOCOL_VERSION,
            });
        }
        Ok((link, info))
    }

    /// The device name used in messages.
    pub fn device(&self) -> &str {
        &self.device
    }

    fn malformed(&self, op: Op, why: &str) -> ProjectorError {
        ProjectorError::Malformed {
            device: self.device.clone(),
            op,
            why: why.into(),
        }
    }

    /// Sends a request and returns the reply payload after its status byte. Idempotent commands
    /// are retried (with a new sequence number) when no reply comes in time.
    pub fn request(&mut self, op: Op, payload: &[u8]) -> Result<Vec<u8>, ProjectorError> {
        let attempts = if op.idempotent() { self.retries + 1 } else { 1 };
        for _ in 0..attempts {
            self.seq = self.seq.wrapping_add(1).max(1); // 0 is reserved for events
            let frame = Frame {
                seq: self.seq,
                op: op as u8,
                payload: payload.to_vec(),
            };
            let io = |source| ProjectorError::Io {
                device: self.device.clone(),
                source,
            };
            self.port.write_all(&frame.encode()).map_err(io)?;
            self.port.flush().map_err(|source| ProjectorError::Io {
                device: self.device.clone(),
                source,
            })?;
            if let Some(reply) = self.wait(self.seq, op as u8 | 0x80, false)? {
                let Some((&st, rest)) = reply.split_first() else {
                    return Err(self.malformed(op, "empty reply"));
                };
                if st != status::OK {
                    return Err(ProjectorError::Status {
                        device: self.device.clone(),
                        op,
                        status: st,
                    });
                }
                return Ok(rest.to_vec());
            }
        }
        Err(ProjectorError::Timeout {
            device: self.device.clone(),
            op,
            timeout_ms: self.timeout.as_millis() as u64,
            attempts,
        })
    }

    /// Reads until the reply (`seq`, `op`) arrives (or, with `events_only`, the next event) or
    /// the timeout passes; queues events and drops stale replies.
    fn wait(
        &mut self,
        seq: u8,
        op: u8,
        events_only: bool,
    ) -> Result<Option<Vec<u8>>, ProjectorError> {
        let deadline = Instant::now() + self.timeout;
        let mut buf = [0u8; 256];
        loop {
            while let Some(f) = self.decoder.next_frame() {
                if f.seq == 0 {
                    if let Some(e) = parse_event(&f) {
                        self.events.push_back(e);
                        if events_only {
                            return Ok(None);
                        }
                    }
                } else if f.seq == seq && f.op == op {
                    return Ok(Some(f.payload));
                }
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
            match self.port.read(&mut buf) {
                Ok(0) => std::thread::sleep(Duration::from_millis(1)),
                Ok(n) => self.decoder.push(&buf[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(source) => {
                    return Err(ProjectorError::Io {
                        device: self.device.clone(),
                        source,
                    });
                }
            }
        }
    }

    /// Waits up to `timeout` for the next event.
    pub fn next_event(&mut self, timeout: Duration) -> Result<Option<Event>, ProjectorError> {
        if let Some(e) = self.events.pop_front() {
            return Ok(Some(e));
        }
        let saved = self.timeout;
        self.timeout = timeout;
        let r = self.wait(0, 0xFF, true); // no reply has seq 0 and op 0xFF
        self.timeout = saved;
        r?;
        Ok(self.events.pop_front())
    }

    /// Blanks the projector and switches its LED off.
    pub fn make_safe(&mut self) -> Result<(), ProjectorError> {
        self.request(Op::Blank, &[])?;
        self.request(Op::Led, &[0, 0, 0]).map(|_| ())
    }

    /// Frame-level diagnostics: (bytes discarded while resynchronising, corrupt frames).
    pub fn link_errors(&self) -> (usize, usize) {
        (self.decoder.discarded_bytes, self.decoder.bad_frames)
    }
}

impl<P: Read + Write> Drop for ProjectorLink<P> {
    /// A lit projector left on is a hardware-safety fault: every exit path blanks it.
    fn drop(&mut self) {
        if let Err(e) = self.make_safe() {
            tracing::error!("could not blank the projector on close: {e}");
        }
    }
}

fn parse_event(f: &Frame) -> Option<Event> {
    match f.op {
        event::PATTERN_EXPOSED if f.payload.len() >= 10 => Some(Event::PatternExposed {
            index: u16::from_le_bytes([f.payload[0], f.payload[1]]),
            timestamp_us: u64::from_le_bytes(f.payload[2..10].try_into().ok()?),
        }),
        event::FINGER_PRESENT if !f.payload.is_empty() => {
            Some(Event::FingerPresent(f.payload[0] != 0))
        }
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hw::sim::projector::{Faults, SimProjectorDevice};
    use serialport::{SerialPort, TTYPort};

    fn pair(faults: Faults) -> (TTYPort, SimProjectorDevice) {
        let (mut host, dev) = TTYPort::pair().expect("a pseudo-terminal pair");
        host.set_timeout(Duration::from_millis(5)).unwrap();
        (host, SimProjectorDevice::spawn(dev, faults))
    }

    #[test]
    fn handshake_and_commands_over_a_real_pty() {
        let (host, dev) = pair(Faults::default());
        let (mut link, info) =
            ProjectorLink::open(host, "pty", Duration::from_millis(1500), 2).unwrap();
        assert_eq!(info.protocol, protocol::PROTOCOL_VERSION);
        assert!(info.model.contains("rollscan-sim"), "{info:?}");
        // One pattern (1 period, no shift, vertical, 8 bit), then timing that cannot work is
        // flagged by validation, as a DLPC350 would.
        link.request(Op::DefinePatterns, &[1, 0, 0, 128, 63, 0, 0, 0, 0, 0, 8])
            .unwrap();
        link.request(Op::SetTiming, &[50, 0, 0, 0, 0x10, 0x27, 0, 0])
            .unwrap(); // 50 µs exposure
        let bits = link.request(Op::Validate, &[]).unwrap();
        assert_ne!(bits[0] & protocol::validation::BAD_EXPOSURE, 0);
        link.request(Op::SetTiming, &[0x40, 0x1F, 0, 0, 0x1B, 0x41, 0, 0])
            .unwrap(); // 8000, 16667
        assert_eq!(link.request(Op::Validate, &[]).unwrap()[0], 0);
        link.request(Op::Led, &[0xF4, 0x01, 1]).unwrap();
        assert!(dev.state().led_on);
        drop(link);
        // Dropping the driver blanked the projector and switched the LED off.
        let s = dev.state();
        assert!(s.blanked && !s.led_on, "{s:?}");
    }

    #[test]
    fn garbage_and_a_lost_reply_are_survived() {
        let (host, dev) = pair(Faults {
            garbage_before_replies: 3,
            drop_replies: 1,
            ..Faults::default()
        });
        let (mut link, _) =
            ProjectorLink::open(host, "pty", Duration::from_millis(1500), 2).unwrap();
        let st = link.request(Op::Status, &[]).unwrap();
        assert_eq!(st.len(), 5);
        let (discarded, _) = link.link_errors();
        assert!(discarded > 0, "the garbage was not seen");
        assert!(dev.state().requests >= 3, "the lost reply was not retried");
    }

    #[test]
    fn a_silent_device_times_out_naming_it() {
        let (host, _dev) = pair(Faults {
            silent: true,
            ..Faults::default()
        });
        let e = ProjectorLink::open(host, "/dev/ttyUSB-projector", Duration::from_millis(50), 1)
            .err()
            .unwrap();
        assert!(e.transient());
        assert!(
            e.to_string().contains("/dev/ttyUSB-projector") && e.to_string().contains("Identify"),
            "{e}"
        );
    }

    #[test]
    fn start_streams_pattern_events_and_error_status_is_reported() {
        let (host, _dev) = pair(Faults {
            error_on: Some(Op::ShowPattern),
            ..Faults::default()
        });
        let (mut link, _) =
            ProjectorLink::open(host, "pty", Duration::from_millis(1500), 2).unwrap();
        link.request(
            Op::DefinePatterns,
            &[
                3, 0, 0, 128, 63, 0, 0, 0, 0, 0, 8, 0, 0, 128, 63, 0, 0, 0, 0, 0, 8, 0, 0, 128, 63,
                0, 0, 0, 0, 0, 8,
            ],
        )
        .unwrap();
        link.request(Op::Start, &[]).unwrap();
        let mut seen = Vec::new();
        while let Some(Event::PatternExposed { index, .. }) =
            link.next_event(Duration::from_millis(1500)).unwrap()
        {
            seen.push(index);
            if seen.len() == 3 {
                break;
            }
        }
        assert_eq!(seen, vec![0, 1, 2]);
        let e = link.request(Op::ShowPattern, &[1]).unwrap_err();
        assert!(
            matches!(
                e,
                ProjectorError::Status {
                    op: Op::ShowPattern,
                    ..
                }
            ),
            "{e}"
        );
    }
}
