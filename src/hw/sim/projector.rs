//! A simulated projector device: the device side of the serial protocol (docs/hardware.md) on
//! one end of a pseudo-terminal, so the real driver runs over a real tty in tests and in the
//! daemon on the simulated rig.
//!
//! Like a DLPC350 it runs a pattern sequence on its own timer once started (one exposure per
//! `period_us`), firing its trigger-out and sending a "pattern exposed" event per pattern; shown
//! single patterns take `switch_us` to load onto the DMD and are confirmed by the same event.
//! The trigger log is what the simulated cameras expose on. Faults can be injected and cleared
//! while it runs ([`SimShared::faults`]).

use crate::hw::clock::monotonic_us;
use crate::hw::protocol::{Decoder, Frame, Op, event, status, validation};
use serialport::{SerialPort, TTYPort};
use std::collections::{BTreeMap, VecDeque};
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Faults to inject into the simulated devices.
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
    /// Extra time a shown pattern takes to reach the DMD, µs.
    pub late_switch_us: u64,
    /// Report a finger on the presence sensor this many times.
    pub finger_events: u32,
    /// Per camera index.
    pub cameras: BTreeMap<usize, CameraFaults>,
}

/// Faults of one simulated camera.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CameraFaults {
    /// Lose this many frames (the sequence number still advances, as a driver's would).
    pub drop_frames: u32,
    /// Lose every n-th frame (0: none), until cleared.
    pub drop_every: u32,
    /// Deliver nothing: every grab times out.
    pub timeout: bool,
    /// The device is gone: grabs and opens fail with ENODEV.
    pub gone: bool,
}

/// One trigger-out pulse: pattern `index` exposed at host time `host_us`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Trigger {
    pub index: u8,
    pub host_us: u64,
}

/// What the device is doing, for cameras to expose and tests to inspect.
#[derive(Clone, Debug, Default)]
pub struct DeviceState {
    pub requests: u32,
    pub patterns: u8,
    pub exposure_us: u32,
    pub period_us: u32,
    /// 0 internal (the device's timer), 1 external.
    pub trigger_mode: u8,
    pub running: bool,
    pub blanked: bool,
    pub led_on: bool,
    /// The pattern on the DMD (None while blank): what the simulated cameras see.
    pub shown: Option<u8>,
    /// Recent trigger-out pulses; `triggers_total` counts every pulse ever fired.
    pub triggers: VecDeque<Trigger>,
    pub triggers_total: u64,
}

impl DeviceState {
    /// The trigger with absolute number `n`, if still in the log.
    pub fn trigger(&self, n: u64) -> Option<Trigger> {
        let first = self.triggers_total - self.triggers.len() as u64;
        n.checked_sub(first)
            .and_then(|i| self.triggers.get(i as usize).copied())
    }
}

/// State shared by the device thread, the simulated cameras and whoever injects faults.
#[derive(Default)]
pub struct SimShared {
    pub state: Mutex<DeviceState>,
    /// Notified on every trigger-out pulse.
    pub trigger: Condvar,
    pub faults: Mutex<Faults>,
}

impl SimShared {
    pub fn state(&self) -> MutexGuard<'_, DeviceState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    pub fn faults(&self) -> MutexGuard<'_, Faults> {
        self.faults.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Device timing.
#[derive(Clone, Copy, Debug)]
pub struct DeviceTiming {
    /// Time a shown pattern takes to load onto the DMD, µs.
    pub switch_us: u64,
}

impl Default for DeviceTiming {
    fn default() -> Self {
        DeviceTiming { switch_us: 300 }
    }
}

/// Longest trigger log kept (more than any pattern schedule).
const TRIGGER_LOG: usize = 256;

/// The device thread; stops when dropped or when the host closes its end.
pub struct SimProjectorDevice {
    shared: Arc<SimShared>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SimProjectorDevice {
    pub fn spawn(port: TTYPort, faults: Faults) -> SimProjectorDevice {
        SimProjectorDevice::spawn_with(port, faults, DeviceTiming::default())
    }

    pub fn spawn_with(
        mut port: TTYPort,
        faults: Faults,
        timing: DeviceTiming,
    ) -> SimProjectorDevice {
        let shared = Arc::new(SimShared {
            state: Mutex::new(DeviceState {
                exposure_us: 8000,
                period_us: 16_667,
                blanked: true,
                ..Default::default()
            }),
            trigger: Condvar::new(),
            faults: Mutex::new(faults),
        });
        let stop = Arc::new(AtomicBool::new(false));
        let (sh, sp) = (shared.clone(), stop.clone());
        let thread = std::thread::Builder::new()
            .name("sim-projector".into())
            .spawn(move || {
                let _ = port.set_timeout(Duration::from_millis(1));
                let mut dev = Device {
                    shared: sh,
                    timing,
                    epoch: Instant::now(),
                    pending_show: None,
                    next_tick: None,
                    tick_index: 0,
                };
                let mut dec = Decoder::default();
                let mut buf = [0u8; 256];
                while !sp.load(Ordering::Relaxed) {
                    match port.read(&mut buf) {
                        Ok(0) => break,
                        Ok(n) => dec.push(&buf[..n]),
                        Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                        Err(_) => break,
                    }
                    let mut out = Vec::new();
                    while let Some(f) = dec.next_frame() {
                        dev.request(&f, &mut out);
                    }
                    dev.tick(&mut out);
                    if !out.is_empty() && port.write_all(&out).is_err() {
                        return;
                    }
                }
            })
            .expect("spawning the simulated projector thread");
        SimProjectorDevice {
            shared,
            stop,
            thread: Some(thread),
        }
    }

    /// The live state and faults, shared with simulated cameras.
    pub fn shared(&self) -> Arc<SimShared> {
        self.shared.clone()
    }

    pub fn state(&self) -> DeviceState {
        // Give a reply in flight time to land before the caller looks.
        std::thread::sleep(Duration::from_millis(20));
        self.shared.state().clone()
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

struct Device {
    shared: Arc<SimShared>,
    timing: DeviceTiming,
    /// The device clock's zero (device timestamps are µs since power-on).
    epoch: Instant,
    /// A shown pattern still loading: (index, when it reaches the DMD).
    pending_show: Option<(u8, Instant)>,
    /// The running sequence's next exposure.
    next_tick: Option<Instant>,
    tick_index: u8,
}

fn event_frame(op: u8, payload: Vec<u8>) -> Frame {
    Frame {
        seq: 0,
        op,
        payload,
    }
}

impl Device {
    fn exposed_event(&self, index: u8, at: Instant) -> Frame {
        let mut b = (index as u16).to_le_bytes().to_vec();
        b.extend_from_slice(&((at - self.epoch).as_micros() as u64).to_le_bytes());
        event_frame(event::PATTERN_EXPOSED, b)
    }

    /// Time-driven work: a shown pattern reaching the DMD, the sequence's exposures, presence.
    fn tick(&mut self, out: &mut Vec<u8>) {
        let now = Instant::now();
        if let Some((k, at)) = self.pending_show
            && now >= at
        {
            self.pending_show = None;
            self.shared.state().shown = Some(k);
            out.extend(self.exposed_event(k, at).encode());
        }
        while let Some(at) = self.next_tick.filter(|&t| now >= t) {
            let mut s = self.shared.state();
            if !s.running || self.tick_index >= s.patterns {
                // The last exposure's period is over: the one-shot sequence ends dark.
                s.running = false;
                s.shown = None;
                self.next_tick = None;
                break;
            }
            let k = self.tick_index;
            s.shown = Some(k);
            let host_us = monotonic_us() - (now - at).as_micros() as u64;
            s.triggers.push_back(Trigger { index: k, host_us });
            s.triggers_total += 1;
            if s.triggers.len() > TRIGGER_LOG {
                s.triggers.pop_front();
            }
            let period = Duration::from_micros(s.period_us as u64);
            drop(s);
            self.shared.trigger.notify_all();
            out.extend(self.exposed_event(k, at).encode());
            self.tick_index += 1;
            self.next_tick = Some(at + period);
        }
        let mut f = self.shared.faults();
        if f.finger_events > 0 {
            f.finger_events -= 1;
            out.extend(event_frame(event::FINGER_PRESENT, vec![1]).encode());
        }
    }

    fn request(&mut self, f: &Frame, out: &mut Vec<u8>) {
        let faults = self.shared.faults().clone();
        self.shared.state().requests += 1;
        if faults.silent {
            return;
        }
        let reply = self.handle(f, &faults);
        let handshake = f.op == Op::Identify as u8;
        let mut fl = self.shared.faults();
        if !handshake && fl.drop_replies > 0 {
            fl.drop_replies -= 1;
            return;
        }
        if fl.garbage_before_replies > 0 {
            fl.garbage_before_replies -= 1;
            // A false SYNC, a truncated header and a stray SYNC with a bad length.
            out.extend_from_slice(&[0xA5, 0x00, 0x5A, 0xFF, 0xA5, 0x5A, 0x07]);
        }
        out.extend(reply.encode());
    }

    /// The reply to a request.
    fn handle(&mut self, f: &Frame, faults: &Faults) -> Frame {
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
            return reply(status::UNKNOWN_OP, &[]);
        };
        if faults.error_on == Some(op) {
            return reply(status::BAD_STATE, &[]);
        }
        let p = &f.payload;
        let mut s = self.shared.state();
        let ok = match op {
            Op::Identify => {
                let mut b = vec![crate::hw::protocol::PROTOCOL_VERSION, 1, 2, 0];
                b.extend_from_slice(b"rollscan-sim DLPC350-like");
                return reply(status::OK, &b);
            }
            Op::DefinePatterns => match p.first() {
                Some(&n) if n > 0 && p.len() == 1 + n as usize * 10 => {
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
                if s.patterns == 0 {
                    bits |= validation::BAD_PATTERN;
                }
                if s.exposure_us > s.period_us {
                    bits |= validation::TRIGGER_OVERLAP;
                } else if s.period_us - s.exposure_us < 200 {
                    bits |= validation::GAP_TOO_SHORT;
                }
                return reply(status::OK, &[bits]);
            }
            Op::SetTiming => match (u32_at(p, 0), u32_at(p, 4)) {
                (Some(e), Some(t)) if t > 0 => {
                    s.exposure_us = e;
                    s.period_us = t;
                    true
                }
                _ => false,
            },
            Op::TriggerMode => match p.first() {
                Some(&m) if m <= 1 => {
                    s.trigger_mode = m;
                    true
                }
                _ => false,
            },
            Op::TriggerOut => p.len() == 9,
            Op::Start if s.patterns == 0 => false,
            Op::Start => {
                s.running = true;
                s.blanked = false;
                self.pending_show = None;
                self.tick_index = 0;
                self.next_tick = Some(Instant::now());
                true
            }
            Op::Pause | Op::Stop => {
                s.running = false;
                self.next_tick = None;
                true
            }
            Op::ShowPattern => match p.first() {
                Some(&k) if k < s.patterns => {
                    s.blanked = false;
                    let load = self.timing.switch_us + faults.late_switch_us;
                    self.pending_show = Some((k, Instant::now() + Duration::from_micros(load)));
                    true
                }
                _ => false,
            },
            Op::Blank => {
                s.blanked = true;
                s.running = false;
                s.shown = None;
                self.pending_show = None;
                self.next_tick = None;
                true
            }
            Op::Led => match p.get(2) {
                Some(&en) if p.len() == 3 => {
                    s.led_on = en != 0;
                    true
                }
                _ => false,
            },
            Op::Status => {
                let b = [s.running as u8, 0, 0, s.led_on as u8, s.blanked as u8];
                return reply(status::OK, &b);
            }
        };
        reply(if ok { status::OK } else { status::BAD_REQUEST }, &[])
    }
}

fn u32_at(p: &[u8], i: usize) -> Option<u32> {
    Some(u32::from_le_bytes(p.get(i..i + 4)?.try_into().ok()?))
}
