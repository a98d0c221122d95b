//! Which stage a scan's processing is in, for the daemon's processing budget (a scan whose
//! processing outlives `daemon.processing_budget_ms` fails naming the stage it was in), and an
//! injectable stall for testing that budget on the simulated rig.
//!
//! The stage is recorded per thread: the daemon's worker for a scan registers a slot with
//! [`track`], and the stages call [`enter`] on that thread as they start (their parallel parts
//! run elsewhere, but they start and end on it). Off the daemon (no slot registered) `enter`
//! costs a thread-local lookup.

use std::cell::RefCell;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Where a scan's processing is, shared between its worker and the daemon.
#[derive(Debug, Default)]
pub struct Stage {
    pub name: &'static str,
    /// Set by the daemon when the budget ran out: the scan has failed, nothing may be written.
    pub cancelled: bool,
    /// Set by the worker as it starts writing the scan folder (then it is not cancelled).
    pub committing: bool,
    /// Set by the worker when its processing has returned (then it is not cancelled either:
    /// its result is on its way).
    pub done: bool,
}

pub type StageSlot = Arc<Mutex<Stage>>;

/// Locks a slot (a panicked holder leaves plain data behind: still usable).
pub fn lock(slot: &StageSlot) -> std::sync::MutexGuard<'_, Stage> {
    slot.lock().unwrap_or_else(|e| e.into_inner())
}

thread_local! {
    static CURRENT: RefCell<Option<StageSlot>> = const { RefCell::new(None) };
}

/// An injected stall: the stage it holds up and for how long.
static STALL: Mutex<Option<(String, Duration)>> = Mutex::new(None);

/// Records this thread's stages into `slot` from now on.
pub fn track(slot: StageSlot) {
    CURRENT.with(|c| *c.borrow_mut() = Some(slot));
}

/// This thread's slot, to carry into work it hands to other threads ([`within`]).
pub fn current() -> Option<StageSlot> {
    CURRENT.with(|c| c.borrow().clone())
}

/// Runs `f` with `slot` as this thread's (a pool thread running part of a scan), then restores
/// the thread's own.
pub fn within<R>(slot: Option<StageSlot>, f: impl FnOnce() -> R) -> R {
    let before = CURRENT.with(|c| std::mem::replace(&mut *c.borrow_mut(), slot));
    let r = f();
    CURRENT.with(|c| *c.borrow_mut() = before);
    r
}

/// Marks the start of `stage` on this thread (and sleeps there if a stall was injected for it).
pub fn enter(stage: &'static str) {
    CURRENT.with(|c| {
        if let Some(slot) = c.borrow().as_ref() {
            lock(slot).name = stage;
        }
    });
    let stall = STALL
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .as_ref()
        .filter(|(s, _)| s == stage)
        .map(|(_, d)| *d);
    if let Some(d) = stall {
        tracing::warn!("stage {stage}: injected stall of {} ms", d.as_millis());
        std::thread::sleep(d);
    }
}

/// Whether this thread's scan may write its folder: false once the daemon cancelled it; true
/// marks it as committing, so the daemon waits for it rather than cancelling it midway.
pub fn begin_commit() -> bool {
    enter("write");
    CURRENT.with(|c| match c.borrow().as_ref() {
        Some(slot) => {
            let mut s = lock(slot);
            if s.cancelled {
                false
            } else {
                s.committing = true;
                true
            }
        }
        None => true,
    })
}

/// A stage that fails the next scan to reach it, once (`ctl inject fail STAGE`).
static FAIL: Mutex<Option<String>> = Mutex::new(None);

/// Injects (or with `None` clears) a one-shot failure of a stage.
pub fn set_failure(stage: Option<&str>) {
    *FAIL.lock().unwrap_or_else(|e| e.into_inner()) = stage.map(String::from);
}

/// Whether a failure was injected for `stage` (and clears it: it fails one scan).
pub fn take_failure(stage: &str) -> bool {
    let mut f = FAIL.lock().unwrap_or_else(|e| e.into_inner());
    if f.as_deref() == Some(stage) {
        *f = None;
        true
    } else {
        false
    }
}

/// Injects (or with `None` clears) a stall of a stage, for tests of the processing budget.
pub fn set_stall(stall: Option<(String, Duration)>) {
    *STALL.lock().unwrap_or_else(|e| e.into_inner()) = stall;
}
