//! A simulated projector device: the device side of the serial protocol (docs/hardware.md) on
//! one end of a pseudo-terminal, so the real driver runs over a real tty in tests. Faults can be
//! injected: garbage bytes before replies, lost replies, an error status, silence.

use crate::hw::protocol::{Decoder, Frame, Op, event, status, validation};
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

/// Faults to inject.
#[derive(Clone, Debug, Default)]
pub struct Faults {
    /// Send this many replies preceded by garbage bytes.
    pub garbage_before_replies: u32,
    /// Drop this many replies (after the handshake).
    pub drop_replies: u32,
    /// Answer this command with an error status.
    pub error_on: Option<Op>,
    /// Never answer.
    pub silent: bool,
}

/// What the device is doing, for tests to inspect.
#[derive(Clone, Debug, Default)]
pub struct DeviceState {
    pub requests: u32,
    pub patterns: u8,
    pub exposure_us: u32,
    pub period_us: u32,
    pub running: bool,
    pub blanked: bool,
    pub led_on: bool,
    /// The pattern on the DMD (None while blank): what the simulated cameras see.
    pub shown: Option<u8>,
}

/// The device thread; stops when dropped or when the host closes its end.
pub struct SimProjectorDevice {
    state: Arc<Mutex<DeviceState>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SimProjectorDevice {
    pub fn spawn(mut port: TTYPort, mut faults: Faults) -> SimProjectorDevice {
        let state = Arc::new(Mutex::new(DeviceState {
            exposure_us: 8000,
            period_us: 16_667,
            blanked: true,
            ..Default::default()
        }));
        let stop = Arc::new(AtomicBool::new(false));
        let (st, sp) = (state.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let _ = port.set_timeout(Duration::from_millis(5));
            let mut dec = Decoder::default();
            let mut buf = [0u8; 256];
            let mut clock_us = 0u64;
            while !sp.load(Ordering::Relaxed) {
                match port.read(&mut buf) {
                    Ok(0) => break,
                    Ok(n) => dec.push(&buf[..n]),
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
                    Err(_) => break,
                }
                while let Some(f) = dec.next_frame() {
                    let mut s = st.lock().unwrap();
                    s.requests += 1;
                    if faults.silent {
                        continue;
                    }
                    let (reply, events) = handle(&f, &mut s, &faults, &mut clock_us);
                    drop(s);
                    let handshake = f.op == Op::Identify as u8;
                    if !handshake && faults.drop_replies > 0 {
                        faults.drop_replies -= 1;
                        continue;
                    }
                    let mut out = Vec::new();
                    if faults.garbage_before_replies > 0 {
                        faults.garbage_before_replies -= 1;
                        out.extend_from_slice(&[0xA5, 0x00, 0x5A, 0xFF, 0xA5, 0x5A, 0x07]);
                    }
                    out.extend(reply.encode());
                    for e in events {
                        out.extend(e.encode());
                    }
                    if port.write_all(&out).is_err() {
                        return;
                    }
                }
            }
        });
        SimProjectorDevice {
            state,
            stop,
            thread: Some(thread),
        }
    }

    /// The live state, shared with simulated cameras (they render what it shows).
    pub fn shared(&self) -> Arc<Mutex<DeviceState>> {
        self.state.clone()
    }

    pub fn state(&self) -> DeviceState {
        // Give a reply in flight time to land before the caller looks.
        std::thread::sleep(Duration::from_millis(20));
        self.state.lock().unwrap().clone()
    }
}

impl Drop for SimProjectorDevice {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn u32_at(p: &[u8], i: usize) -> Option<u32> {
    Some(u32::from_le_bytes(p.get(i..i + 4)?.try_into().ok()?))
}

/// The reply to a request, and any events it triggers.
fn handle(
    f: &Frame,
    s: &mut DeviceState,
    faults: &Faults,
    clock_us: &mut u64,
) -> (Frame, Vec<Frame>) {
    let reply = |st: u8, body: &[u8]| {
        let mut payload = vec![st];
        payload.extend_from_slice(body);
        Frame {
            seq: f.seq,
            op: f.op | 0x80,
            payload,
        }
    };
    let Some(op) = Op::from_u8(f.op) else {
        return (reply(status::UNKNOWN_OP, &[]), vec![]);
    };
    if faults.error_on == Some(op) {
        return (reply(status::BAD_STATE, &[]), vec![]);
    }
    let p = &f.payload;
    let mut events = Vec::new();
    let ok = match op {
        Op::Identify => {
            let mut b = vec![crate::hw::protocol::PROTOCOL_VERSION, 1, 2, 0];
            b.extend_from_slice(b"rollscan-sim DLPC350-like");
            return (reply(status::OK, &b), vec![]);
        }
        Op::DefinePatterns => match p.first() {
            Some(&n) if p.len() == 1 + n as usize * 10 => {
                s.patterns = n;
                true
            }
            _ => false,
        },
        Op::Validate => {
            let mut bits = 0;
            if s.exposure_us < 100 {
                bits |= validation::BAD_EXPOSURE;
            }
            if s.exposure_us > s.period_us {
                bits |= validation::TRIGGER_OVERLAP;
            }
            if s.period_us.saturating_sub(s.exposure_us) < 200 && s.exposure_us <= s.period_us {
                bits |= validation::GAP_TOO_SHORT;
            }
            return (reply(status::OK, &[bits]), vec![]);
        }
        Op::SetTiming => match (u32_at(p, 0), u32_at(p, 4)) {
            (Some(e), Some(t)) => {
                s.exposure_us = e;
                s.period_us = t;
                true
            }
            _ => false,
        },
        Op::TriggerMode | Op::TriggerOut => true,
        Op::Start => {
            s.running = true;
            s.blanked = false;
            for k in 0..s.patterns as u16 {
                let mut b = k.to_le_bytes().to_vec();
                b.extend_from_slice(&clock_us.to_le_bytes());
                *clock_us += s.period_us as u64;
                events.push(Frame {
                    seq: 0,
                    op: event::PATTERN_EXPOSED,
                    payload: b,
                });
            }
            true
        }
        Op::Pause | Op::Stop => {
            s.running = false;
            true
        }
        Op::ShowPattern => match p.first() {
            Some(&k) if k < s.patterns.max(1) || s.patterns == 0 => {
                s.blanked = false;
                s.shown = Some(k);
                true
            }
            _ => false,
        },
        Op::Blank => {
            s.blanked = true;
            s.running = false;
            s.shown = None;
            true
        }
        Op::Led => match p.get(2) {
            Some(&en) => {
                s.led_on = en != 0;
                true
            }
            None => false,
        },
        Op::Status => {
            let b = [s.running as u8, 0, 0, s.led_on as u8, s.blanked as u8];
            return (reply(status::OK, &b), vec![]);
        }
    };
    (
        reply(if ok { status::OK } else { status::BAD_REQUEST }, &[]),
        events,
    )
}
