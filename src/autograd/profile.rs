//! Wall time per op, for finding where a step goes (`GO_N3RDET_OP_PROFILE=1 cargo bench --bench detector`,
//! README "Benchmarks").
//!
//! Between [`start`] and [`stop`] on a thread, each op result made on it is charged the time
//! since the previous one made on that thread (so glue between two ops is charged to the second), and each
//! backward closure, with the gradient accumulation after it, is charged to its op. Timing never changes a
//! value: it only reads the clock.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::time::Instant;

/// Seconds and calls per op name: forward, backward.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OpTime {
    /// Forward seconds (see the module doc for what is charged).
    pub forward: f64,
    /// Backward seconds.
    pub backward: f64,
    /// Forward calls.
    pub calls: usize,
}

/// What one profiling thread has collected: the time of its last op result, and the times per op.
struct Collected {
    last: Instant,
    times: HashMap<&'static str, OpTime>,
}

thread_local! {
    static COLLECTED: RefCell<Option<Collected>> = const { RefCell::new(None) };
    /// Inside a backward pass: ops made by backward closures are charged to the closure, not as forwards.
    static IN_BACKWARD: Cell<bool> = const { Cell::new(false) };
}

/// Starts (or restarts) profiling the ops made on this thread (other threads are not profiled).
pub fn start() {
    COLLECTED.with(|c| {
        *c.borrow_mut() = Some(Collected {
            last: Instant::now(),
            times: HashMap::new(),
        })
    });
}

/// Stops profiling on this thread and returns what was collected, the op with the most time first.
pub fn stop() -> Vec<(&'static str, OpTime)> {
    let times = COLLECTED.with(|c| c.borrow_mut().take().map(|c| c.times));
    let mut v: Vec<_> = times.unwrap_or_default().into_iter().collect();
    v.sort_by(|a, b| {
        let t = |o: &OpTime| o.forward + o.backward;
        t(&b.1).total_cmp(&t(&a.1)).then(a.0.cmp(b.0))
    });
    v
}

/// Charges `f` to op `name` on this thread, if it is profiling (with the seconds since the last charge), and
/// restarts the clock.
fn charge(name: &'static str, f: impl FnOnce(&mut OpTime, f64)) {
    COLLECTED.with(|c| {
        if let Some(c) = c.borrow_mut().as_mut() {
            let now = Instant::now();
            let since = (now - c.last).as_secs_f64();
            f(c.times.entry(name).or_default(), since);
            c.last = now;
        }
    });
}

/// Charges the time since the previous op result on this thread to forward op `name`.
pub(crate) fn forward(name: &'static str) {
    if IN_BACKWARD.with(|b| b.get()) {
        return;
    }
    charge(name, |o, since| {
        o.forward += since;
        o.calls += 1;
    });
}

/// Runs `f` (op `name`'s backward, or the gradient sums under the name "(gradient sums)") and charges its
/// time.
pub(crate) fn backward<R>(name: &'static str, f: impl FnOnce() -> R) -> R {
    if COLLECTED.with(|c| c.borrow().is_none()) {
        return f();
    }
    let t = Instant::now();
    let outer = IN_BACKWARD.with(|b| b.replace(true));
    let r = f();
    IN_BACKWARD.with(|b| b.set(outer));
    let secs = t.elapsed().as_secs_f64();
    // the backward pass's own time is not the next forward op's
    charge(name, |o, _| o.backward += secs);
    r
}

/// A markdown table of `times` (from [`stop`]) over `steps` steps: ms per step forward and backward, share of
/// the total, calls per step.
pub fn table(times: &[(&'static str, OpTime)], steps: usize) -> String {
    let total: f64 = times.iter().map(|(_, o)| o.forward + o.backward).sum();
    let per = |s: f64| 1e3 * s / steps.max(1) as f64;
    let mut out = String::from("| op | fwd ms | bwd ms | share | calls |\n|---|---|---|---|---|\n");
    for (name, o) in times {
        out += &format!(
            "| {name} | {:.1} | {:.1} | {:.1}% | {} |\n",
            per(o.forward),
            per(o.backward),
            100.0 * (o.forward + o.backward) / total.max(f64::MIN_POSITIVE),
            o.calls / steps.max(1)
        );
    }
    out += &format!("| all | | | {:.1} ms per step | |\n", per(total));
    out
}
